"""What a user runs (above the report, which a job writes, and below the CLI): an experiment
(:mod:`~ocm.jobs.experiment`, prepared by :mod:`~ocm.jobs.setup`), a vehicle's life
(:mod:`~ocm.jobs.life`), sweeps and fleets on Dask (:mod:`~ocm.jobs.fleet`), identification
from a recorded file (:mod:`~ocm.jobs.identification`), open-loop simulation and the demo
runs (:mod:`~ocm.jobs.simulate`), the speed benchmark (:mod:`~ocm.jobs.bench`).
"""
