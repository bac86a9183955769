"""`sweep search`: an Optuna search over the alignment weights, in the results database.

study.py opens the study (storage, sampler, pruner); space.py is the search space (a
Setting and its runs); objectives.py reads a trial's values from its runs' evaluations;
pruning.py is the worker's side (report each validation, ask whether to stop); runner.py
drives the trials through the scheduler and confirms the best settings.
"""
