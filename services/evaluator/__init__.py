"""The evaluator service (``python -m services.evaluator``): follows a run's weight versions and scores them in the
clean and attacked environments (see service.py; the paper's Table 2 layout in table.py)."""
