"""``ocm design``: a parameter set for a config's model, or for the model an identification found."""

from __future__ import annotations

import json
from pathlib import Path

from cognitive import design as ds
from cognitive.identify import IdentificationError
from cognitive.pareto import TargetVector
from controller.params import Envelope
from ocm.config import ConfigError, ExperimentConfig
from ocm.jobs.setup import user_objectives
from ocm.layers.cognitive import identified_plant
from ocm.layers.methods import design_method
from ocm.store.files import write_text

__all__ = ["design_file"]


def design_file(cfg: ExperimentConfig, out: Path, identification: Path | None = None, search_path=(),
                w2_deadband: bool | None = None) -> dict:
    """A parameter set for ``cfg``'s ``[nominal]`` model (with the estimates of an
    ``identification.json`` put in, if given) by the config's ``[ocm] design`` method and
    envelope, written to ``out`` (JSON, as ``ocm replay`` and ``ocm export-c`` read it);
    returns the set's id, the model and the design report's figures, with a ``warning`` where
    the set does not hold the dead-zone condition. ``w2_deadband``: the set's w2 correction
    gets a deadband of half the ``[sensors]`` quantum, as deep as the dead-zone condition
    allows (:func:`cognitive.design.w2_deadband_set`; none where it allows none); default
    ``[ocm] w2_deadband`` (on where ``[sensors]`` has a quantum)."""
    if w2_deadband is None:
        w2_deadband = cfg.w2_deadband_quantum is not None
    elif w2_deadband and not cfg.sensors.w2_quantisation_rad_s > 0.0:
        raise ConfigError("--w2-deadband needs the wheel speed's quantum: [sensors] w2_quantisation_rad_s is 0")
    model = cfg.nominal_plant
    taken = {}
    if identification is not None:
        try:
            doc = json.loads(Path(identification).read_text())
            params = doc["params"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise IdentificationError(f"{identification}: not an identification.json of `ocm identify` ({e})") from None
        if not doc.get("identifiable", {}).get("value", False):
            raise IdentificationError(f"{identification}: the identification says the record does not pin the "
                                      f"model down ({doc.get('identifiable', {}).get('reason')}); not designing on it")  # fmt: skip
        taken = {name: float(value) for name, value in params.items()}
        # as the OCM takes an identification: the estimated J2 is the effective one (the vehicle
        # of a road load lumped in), the wheel side is that less the vehicle's inertia
        model = identified_plant(model, taken)
    oc = cfg.ocm
    env = Envelope(T_ctrl_max_Nm=oc.T_ctrl_max_Nm, rate_limit_Nm_per_s=oc.rate_limit_Nm_per_s)
    method = design_method(oc.design, TargetVector(**oc.target.model_dump()), user_objectives(cfg, search_path), search_path,
                           cfg.sensors.w2_frame_period_samples,
                           cfg.sensors.w2_quantisation_rad_s if w2_deadband else None)  # fmt: skip
    res = method(ds.NominalPlant.from_plant(model), cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples, env)
    ps, rep = res.parameter_set, res.report
    write_text(Path(out), ps.model_dump_json(indent=2))
    dz = getattr(rep, "dead_zone", None) or {}
    out_doc = {"parameter_set": ps.id, "out": str(out), "method": res.method, "identified": taken,
               "drive_train_damping": rep.drive_train_damping[0], "modulus_margin": rep.modulus_margin[0],
               "min_damping_1_40_hz": list(rep.min_damping_1_40_hz)}  # fmt: skip
    if w2_deadband:  # {rad_s, depth}, or why there is none
        out_doc["w2_deadband"] = res.diagnostics["w2_deadband"]
    if dz:
        out_doc["dead_zone"] = {"met": dz["met"], "min_damping": min(dz["min_damping"]), "radius": max(dz["radius"])}
        if not dz["met"]:
            out_doc["warning"] = ("the set does not hold the dead-zone condition: the OCM would keep damping off with it "
                                  "(its validation gate refuses it); " + "; ".join(n for n in rep.notes if "dead-zone" in n))  # fmt: skip
    return out_doc
