"""The operator-controller module: experiments, CLI, results. ``ocm.run(config)`` runs an
experiment (see :func:`ocm.jobs.experiment.run`); ``ocm.OCM`` is the module of one vehicle
(:class:`ocm.layers.module.OCM`).

Sub-packages, bottom up (each imports only those below it): :mod:`ocm.store` (files, tables,
the records' columns; with :mod:`ocm.config` and :mod:`ocm.plugins`), :mod:`ocm.loop` (the
compiled closed loop), :mod:`ocm.evaluate` (KPIs, the standard drives), :mod:`ocm.layers` (the
three layers on one clock), :mod:`ocm.report` (figures and HTML), :mod:`ocm.jobs` (experiment,
life, fleet, identification, simulation, benchmark), :mod:`ocm.cli`.
"""


def run(config, out=None, **kwargs):
    """Run an experiment config (an :class:`ocm.config.ExperimentConfig` or the path of a TOML
    file); with ``out``, write the results folder. Returns :class:`ocm.jobs.experiment.Results`."""
    from ocm.jobs.experiment import run as run_experiment

    return run_experiment(config, out, **kwargs)


def __getattr__(name):
    if name == "OCM":
        from ocm.layers.module import OCM

        return OCM
    raise AttributeError(f"module 'ocm' has no attribute {name!r}")
