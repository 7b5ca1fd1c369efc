"""The phantom sweeps' held-out test split: at least 8 sequences, every material x lighting combination,
none of them trained or validated on, every test frame evaluated (the claims and the README rest on it)."""
from pathlib import Path

import pytest

from softennet.data.phantom.options import PhantomOptions, options_from_config, sequence_name
from softennet.sweep.spec import load_sweep

REPO = Path(__file__).resolve().parents[1]
PHANTOM_SWEEPS = ["table1.yaml", "table2.yaml", "table3.yaml", "pseudo.yaml"]


def _combinations(options: PhantomOptions, names) -> set:
    index = {sequence_name(i): i for i in range(options.sequences)}
    return {options.variant(index[n]) for n in names}


@pytest.mark.parametrize("name", PHANTOM_SWEEPS)
def test_the_phantom_sweeps_test_on_nine_held_out_sequences_of_every_combination(name):
    spec = load_sweep(REPO / "sweeps" / "phantom" / name)
    for v in spec.variants:
        data = v.config.data
        options = options_from_config(data.phantom)
        every = [sequence_name(i) for i in range(options.sequences)]
        test, val = list(data.test_sequences), list(data.val_sequences)
        train = [n for n in every if n not in test + val]
        assert len(test) >= 8 and set(test) <= set(every)
        assert not set(test) & set(train + val)
        assert _combinations(options, test) == {(m, li) for m in options.materials for li in options.lightings}
        assert train == [f"S{i}" for i in range(1, 8)]  # the training data of the 9-sequence phantom
        assert data.max_eval_frames >= len(test) * options.frames  # no test frame left out


def test_the_split_on_a_tiny_phantom_gives_every_test_frame_of_every_combination(phantom_cache):
    """base.yaml's data block, the phantom shrunk to 4 frames of 32 px: the test items are every frame
    of S9-S17 (each with at least one neighbour), whose manifest entries hold all nine combinations."""
    import yaml

    from softennet.config import load_config
    from softennet.data.pairs import PairDataset, load_sequences

    base = yaml.safe_load((REPO / "sweeps" / "phantom" / "base.yaml").read_text())
    data = {**base["data"], "phantom": {**base["data"]["phantom"], "frames": 4, "size": 32}, "height": 32,
            "width": 32, "cache_dir": str(phantom_cache)}
    cfg = load_config({"extends": "cpu", "data": data, "device": "cpu"})
    seqs, layout, manifest, _ = load_sequences(cfg.data)
    test = PairDataset(cfg.data, "test", sequences=seqs, layout=layout, manifest=manifest)
    names = [f"S{i}" for i in range(9, 18)]
    assert [s.name for s in test.sequences] == names
    assert len(test) == 9 * 4
    listed = {entry["name"]: (entry["material"], entry["lighting"]) for entry in manifest["sequences"]}
    assert {listed[n] for n in names} == {(m, li) for m in (1, 2, 3) for li in (1, 2, 3)}
    train = PairDataset(cfg.data, "train", sequences=seqs, layout=layout, manifest=manifest)
    assert [s.name for s in train.sequences] == [f"S{i}" for i in range(1, 8)]
