"""The bottom of ``ocm``: what is written to and read from disk, with no knowledge of how it
was computed.

- :mod:`~ocm.store.columns`: the column list of every record the tool writes (one list each);
- :mod:`~ocm.store.files`: atomic, durable writes; the resolved config's bytes;
- :mod:`~ocm.store.tables`: recorded data files (Parquet or CSV) as float64 columns;
- :mod:`~ocm.store.events`: the events table of a results folder;
- :mod:`~ocm.store.life`: a life's folder (manifest, epoch tables);
- :mod:`~ocm.store.fleet`: a fleet's folder (its runs and their labels).
"""
