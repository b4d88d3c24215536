"""Calibration from logs (system identification): the run log (`log`), replaying logged windows on a
candidate model (`replay`), the fit (`fit`) and the parameter files `--hand-params` reads (`params`)."""
