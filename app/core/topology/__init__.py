"""Topology discovery (paper Section III-B/C): range data, the link model, start, nonlinear least squares with the survey (eq. 12-16), outliers, heights, the result and its JSON."""
