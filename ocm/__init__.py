"""The operator-controller module: experiments, CLI, results. ``ocm.run(config)`` runs an
experiment (see :func:`ocm.experiment.run`)."""


def run(config, out=None, **kwargs):
    """Run an experiment config (an :class:`ocm.config.ExperimentConfig` or the path of a TOML
    file); with ``out``, write the results folder. Returns :class:`ocm.experiment.Results`."""
    from ocm.experiment import run as _run

    return _run(config, out, **kwargs)


def __getattr__(name):
    if name == "OCM":
        from ocm.core import OCM

        return OCM
    raise AttributeError(f"module 'ocm' has no attribute {name!r}")
