"""Cost-weight search: task scores, search spaces, the Optuna study, executors and reports."""
