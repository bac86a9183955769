"""`sweep report`: the paper's tables, significance against the baseline, figures and the
search section, computed from the results database alone.

tables.py computes (TableResult), significance.py tests (and adjusts and sizes them),
grounding.py gives each aligned row's grounding diagnostics, paper.py holds the published
values; layout.py, latex.py, markdown.py and figures.py present; search.py reports an Optuna
search; writer.py writes the files (paths.py keeps them inside the report folder).
"""
