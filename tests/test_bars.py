"""Progress bars draw on stderr: stdout carries only what a command means to print."""


def test_progress_bar_draws_on_stderr(capsys):
    from softennet.bars import progress_bar

    with progress_bar() as bar:
        task = bar.add_task("counting", total=2)
        bar.advance(task, 2)
    out, err = capsys.readouterr()
    assert out == "" and "counting" in err


def test_phantom_rendering_progress_stays_off_stdout(tiny_config, tmp_path, capsys):
    """`FRAMES=$(python -c "...render...")` must capture the path alone, not the bar."""
    from softennet.data.phantom import ensure_phantom, options_from_config

    options = options_from_config(tiny_config(**{"data.phantom.seed": 11}).data.phantom)
    ensure_phantom(options, tmp_path / "cache", progress=True)
    out, err = capsys.readouterr()
    assert out == "" and "phantom" in err
