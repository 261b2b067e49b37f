"""Studies of a controller off the loop: Monte Carlo sweeps over the robot's uncertainty
(``rada sweep``, ``rada scenario --replay``), weight tuning to a spec (``rada tune``), and the
engines their chunks run on (this process, or a Dask cluster, whose workers run
``dask_worker``). The control logic itself is ``controllers.montecarlo`` and
``controllers.tune``; the console's own folder for both is ``app.console.robustness``."""
