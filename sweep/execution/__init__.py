"""Execution: training a sweep's runs on this machine's slots.

    scheduler.py   SweepScheduler: claims runs, launches workers into slots, settles their runs
    slots.py       where a run executes (a GPU, or a share of the CPU cores)
    launchers.py   how a worker process starts (the Launcher interface: exec, fork)
    preparation.py the shared preparation, once per sweep, in a child process
    worker.py      one run in its own process: claim, heartbeat, train, record
    protocol.py    what the scheduler and its workers agree on (exit statuses, run folders)

Imports go one way: scheduler -> launchers -> worker -> protocol; the worker never imports
the scheduler, and both talk through the results database.
"""
