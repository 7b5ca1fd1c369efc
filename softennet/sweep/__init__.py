"""Declarative sweeps: spec grammar and expansion, the run store, executors and the scheduler.

- :mod:`softennet.sweep.spec`: ``load_sweep(path) -> SweepSpec`` (validated, expanded, content-hashed)
- :mod:`softennet.sweep.state`: ``RunState``, ``Outcome`` (str enums) and ``RunStatus`` (``status.json``)
- :mod:`softennet.sweep.store`: ``RunStore(root)``: run directories, states, leases, the index
- :mod:`softennet.sweep.lease`: race-free per-run leases with heartbeats and stale takeover
- :mod:`softennet.sweep.worker`: train one variant under a lease (what every executor runs)
- :mod:`softennet.sweep.executors`: ``inline``, ``local`` (process pool) and ``ray``, one ``Executor`` protocol
- :mod:`softennet.sweep.scheduler`: ``Scheduler``: train what is missing, retry failures, show progress
- :mod:`softennet.sweep.select`: ``select_winner(specs, store)``

The sweep layer knows the training core only through ``softennet.training.train.train(config, run_dir)`` and
the files it writes. Importing this package (and ``spec``/``state``/``store``) does not import torch.
"""
