"""Everything that decides commands: the thesis's controllers, the one closed loop, the registry
of controller names, step tests, metrics, Monte Carlo, tuning and calibration. Imports
``rada_model`` only (``docs/architecture.md``)."""
