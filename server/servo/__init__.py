"""Functional core: pose estimation and the control law as pure functions on numpy arrays,
plus the servo loop that drives them over the device ports."""
