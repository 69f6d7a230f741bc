"""How well a set damps, measured on the compiled loop (above :mod:`ocm.loop`, below the
layers, whose cognitive layer scores its options with it).

- :mod:`~ocm.evaluate.kpi`: the damping KPIs of a drive against the same drive without control;
- :mod:`~ocm.evaluate.paper`: the seed's plant and drive, the standard manoeuvres (tip-in, zero
  crossing), runs with and without a set;
- :mod:`~ocm.evaluate.tune`: tuning G_c on the nonlinear loop by the KPIs;
- :mod:`~ocm.evaluate.life`: KPIs over a life (fatigue damage, the life's summary).
"""
