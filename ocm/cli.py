"""The ``ocm`` command line. Exit codes: 0 success, 2 bad input (a message names what is wrong),
1 internal failure."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    add_completion=False,
    pretty_exceptions_enable=False,
    no_args_is_help=True,
    # plain help text: rich markup would take the config tables named in it ([aging], [sensors],
    # ...) for style tags and drop them
    rich_markup_mode=None,
    help="Self-optimising active damping of EV drive-train oscillations (operator-controller module).",
)


def _fail_input(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _load(config: Path):
    """The config of ``config`` and its plug-ins' search path (the config's folder, then the
    current one), its plug-ins imported and an FMU plant checked (ConfigError or PluginError
    when it cannot be used)."""
    from ocm.config import load_config
    from ocm.plugins import import_plugins, search_path_of

    cfg = load_config(config)
    search_path = search_path_of(config, Path.cwd())
    import_plugins(cfg, search_path)
    if cfg.plant.model == "fmu":  # the FMU loads, its variables exist, its outputs are finite
        from sim.fmu import load_fmu

        load_fmu(cfg.plant)
    return cfg, search_path


@app.command()
def bench(
    json_out: bool = typer.Option(False, "--json", help="print one JSON object only"),
    quick: bool = typer.Option(False, "--quick", help="shorter horizons (10^6 steps, 200 vehicles)"),
    no_cold: bool = typer.Option(False, "--no-cold-compile", help="skip the cold-cache compile measurement"),
) -> None:
    """Measure the closed-loop reference workload of shared/bench/SPEC.md."""
    from ocm.jobs.bench import run_benchmark

    res = run_benchmark(quick=quick, cold_compile=not no_cold)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(json.dumps(res, indent=2))
    if not res["checks_pass"]:
        typer.echo("check values disagree with the SPEC's reference values", err=True)
        raise typer.Exit(1)


@app.command()
def schema() -> None:
    """Print the JSON Schema of the experiment config."""
    from ocm.config import ExperimentConfig

    typer.echo(json.dumps(ExperimentConfig.model_json_schema(), indent=2))


@app.command()
def validate(config: Path = typer.Argument(..., help="experiment config (TOML)")) -> None:
    """Check an experiment config without running it."""
    from ocm.config import ConfigError
    from ocm.plugins import PluginError

    try:
        cfg, _ = _load(config)
    except (ConfigError, PluginError) as e:
        _fail_input(str(e))
    from sim.plant import first_mode_hz, plant_record

    if cfg.plant.model == "user":  # the model imports, its parameters match, it evaluates
        try:
            plant_record(cfg.plant, cfg.timing)
        except PluginError as e:
            _fail_input(str(e))
    what = ""
    if cfg.is_fleet:
        from ocm.jobs.fleet import expand

        try:
            runs = expand(cfg)
        except ConfigError as e:
            _fail_input(str(e))
        what = f"; a fleet of {len(runs)} run(s)"
    if cfg.aging is not None:
        a = cfg.aging
        what += f"; a life of {a.years:g} years, {a.km:,.0f} km in {a.epochs} epochs, modes {', '.join(a.modes)}"
    from cognitive.delay import warn_long_delay

    warn_long_delay(cfg.sensors.w2_delay_samples, cfg.timing.sample_time_s)  # what a design will cost, before any
    typer.echo(
        f"{config}: valid; plant {cfg.plant.model}, first mode {first_mode_hz(cfg.plant):.3f} Hz, "
        f"{len(cfg.scenario)} scenario(s): {', '.join(s.name for s in cfg.scenario)}{what}"
    )


@app.command()
def simulate(
    config: Path = typer.Argument(..., help="experiment config (TOML)"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the recorded signals as CSV files into this folder"),
    decimation: int = typer.Option(1, "--decimation", min=1, help="record every n-th tick"),
    overwrite: bool = typer.Option(False, "--overwrite", help="allow writing into an existing folder"),
) -> None:
    """Simulate every scenario of a config open loop (no damping control) and summarise it."""
    from ocm.config import ConfigError
    from ocm.plugins import PluginError
    from ocm.jobs.simulate import run_open_loop

    try:
        cfg, _ = _load(config)
    except (ConfigError, PluginError) as e:
        _fail_input(str(e))
    if out is not None and out.exists() and any(out.iterdir()) and not overwrite:
        _fail_input(f"{out} exists and is not empty; pass --overwrite to write into it")
    try:
        summary = run_open_loop(cfg, out=out, decimation=decimation)
    except PluginError as e:
        _fail_input(str(e))
    typer.echo(json.dumps(summary, indent=2))


@app.command()
def run(
    config: Optional[Path] = typer.Argument(None, help="experiment config (TOML); with --resume, optional"),
    out: Optional[Path] = typer.Option(None, "--out", help="results folder"),
    overwrite: bool = typer.Option(False, "--overwrite", help="allow writing into an existing, non-empty folder"),
    resume: Optional[Path] = typer.Option(None, "--resume", help="continue the life run (or fleet) in this folder "
                                          "from its last committed epoch"),  # fmt: skip
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="fleets: local Dask workers (default: cores)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="fleets: address of a Dask scheduler "
                                            "(default: $DASK_SCHEDULER_ADDRESS, else a local cluster)"),  # fmt: skip
    no_figures: bool = typer.Option(False, "--no-figures", help="skip the figures (faster)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar, no summary table"),
) -> None:
    """Run an experiment: identification, design, every scenario without and with the OCM;
    writes the results folder (summary.json, timeseries/, events.parquet, figures/, report.html).
    With [aging]: a vehicle's life in epochs (epochs/*.parquet, timeseries.zarr, manifest.json;
    --resume DIR continues a killed run). With [sweep] or [monte_carlo]: a fleet of runs on
    dask.distributed (runs/<id>/, fleet.json, summary.json, report.html)."""
    from ocm.config import ConfigError
    from ocm.plugins import PluginError
    from ocm.store.files import ResultsFolderError
    from ocm.store.life import ResumeError

    if resume is not None and out is not None and out != resume:
        _fail_input(f"--out {out} and --resume {resume} name different folders; give one")
    out = resume if resume is not None else out
    if out is None:
        _fail_input("give the results folder: --out DIR (or --resume DIR to continue a run)")
    if config is None and resume is None:
        _fail_input("give the experiment config (or --resume DIR to continue a run from its folder)")
    try:
        if config is not None:
            cfg, search_path = _load(config)
        else:  # resume from the folder's own config; plug-ins from the current folder
            from ocm.config import ExperimentConfig

            cfg_file = resume / "config.json"
            if not cfg_file.is_file():
                _fail_input(f"{resume} holds no config.json: not a results folder of ocm run")
            try:
                cfg = ExperimentConfig.model_validate_json(cfg_file.read_bytes())
            except ValueError as e:  # pydantic's ValidationError is one
                _fail_input(f"{cfg_file} is not a valid configuration of this version: {e}")
            search_path = (str(Path.cwd()),)
        if cfg.is_fleet:
            from ocm.jobs.fleet import run_fleet

            res = run_fleet(cfg, out, workers=workers, scheduler=scheduler, overwrite=overwrite, resume=resume is not None,
                            progress=not quiet, figures=not no_figures, search_path=search_path)  # fmt: skip
            if not quiet:
                typer.echo(json.dumps({k: v for k, v in res.summary.items() if k != "scenarios"}, indent=1))
                typer.echo(f"results in {out}/ (open {out}/report.html)")
            return
        if cfg.aging is not None:
            from ocm.jobs.life import run_life
            from ocm.report.text import life_table

            res = run_life(cfg if config is not None else None, out, overwrite=overwrite, resume=resume is not None,
                           progress=not quiet, figures=not no_figures, search_path=search_path)  # fmt: skip
            if not quiet:
                typer.echo(life_table(res.summary))
                typer.echo(f"results in {out}/ (open {out}/report.html)")
            return
        if resume is not None:
            _fail_input(f"--resume continues a life run ([aging]) or a fleet; {config or resume} is a single experiment")
        from ocm.jobs.experiment import run as run_experiment

        res = run_experiment(cfg, out, overwrite=overwrite, progress=not quiet, figures=not no_figures, source=config,
                             search_path=search_path)  # fmt: skip
    except (ConfigError, ResultsFolderError, ResumeError, PluginError) as e:
        _fail_input(str(e))
    if not quiet:
        from ocm.report.text import summary_table

        typer.echo(summary_table(res.summary))
        typer.echo(f"results in {out}/ (open {out}/report.html)")


@app.command()
def report(results: Path = typer.Argument(..., help="results folder written by `ocm run`")) -> None:
    """Rebuild report.html from a results folder."""
    from ocm.report import ReportError, write_report

    if not results.is_dir():
        _fail_input(f"{results}: no such folder")
    try:
        path = write_report(results)
    except ReportError as e:
        _fail_input(str(e))
    typer.echo(str(path))


@app.command()
def identify(
    data: Path = typer.Argument(..., help="recorded data, Parquet or CSV: t_s, T_ref_Nm or T_mot_Nm, w1_rad_s, w2_rad_s (as received over CAN), optional T_load_Nm, w2_valid"),
    config: Path = typer.Option(..., "--config", help="experiment config: [nominal] gives the guesses, [sensors] the CAN delay and quantisation"),
    out: Path = typer.Option(..., "--out", help="folder for identification.json and figures/identification_fit.png"),
    estimate: str = typer.Option("J2_kgm2,stiffness_Nm_per_rad,backlash_half_width_rad", "--estimate",
                                 help="comma-separated parameters to estimate (also damping_Nms_per_rad, motor_bandwidth_hz)"),
    horizon_s: float = typer.Option(0.2, "--horizon-s", min=0.005, help="prediction horizon of the fit"),
) -> None:
    """Grey-box identification of the drive train from a recorded drive (seed Fig. 3)."""
    from cognitive.identify import ESTIMABLE, IdentificationError
    from ocm.config import ConfigError
    from ocm.jobs.identification import identify_file
    from ocm.plugins import PluginError
    from ocm.store.tables import RecordFileError

    names = tuple(e.strip() for e in estimate.split(",") if e.strip())
    bad = [e for e in names if e not in ESTIMABLE]
    if bad or not names:
        _fail_input(f"--estimate: unknown parameter(s) {bad or names}; choose from {list(ESTIMABLE)}")
    try:
        cfg, _ = _load(config)
        doc = identify_file(data, cfg, out, estimate=names, horizon_s=horizon_s)
    except (ConfigError, RecordFileError, IdentificationError, PluginError) as e:
        _fail_input(str(e))
    typer.echo(json.dumps(doc, indent=2))
    if not doc["identifiable"]["value"]:
        typer.echo(f"not identifiable: {doc['identifiable']['reason']}", err=True)


@app.command("import")
def import_log(
    log: Path = typer.Argument(..., help="CAN log: .blf, .asc, .log (candump -L), .trc, or .mf4 with bus logging"),
    dbc: Path = typer.Option(..., "--dbc", help="the vehicle's DBC file"),
    signals: Path = typer.Option(..., "--signals", help="signal map (TOML): which signals are w1, T_mot, T_ref, w2"),
    out: Path = typer.Option(..., "--out", help="the record to write (.parquet); its frame timing goes beside it as .json"),
) -> None:
    """Import a vehicle's CAN log into the record `ocm identify` and `ocm replay` read."""
    from ocm.jobs import canlog

    try:
        smap = canlog.load_signal_map(signals)
        res = canlog.import_log(log, dbc, smap)
        rec, side = canlog.write_import(res, out)
    except canlog.LogImportError as e:
        _fail_input(str(e))
    typer.echo(canlog.timing_table(res.metadata))
    typer.echo(f"{res.metadata['n_ticks']} ticks of {res.metadata['tick_s']:g} s in {rec} (frame timing in {side})")


@app.command()
def replay(
    record: Path = typer.Argument(..., help="record (Parquet or CSV; e.g. from `ocm import`)"),
    params: Path = typer.Option(..., "--params", help="parameter set (JSON, as written to paramsets/<id>.json)"),
    out: Path = typer.Option(..., "--out", help="folder for replay.parquet, monitor.parquet, replay.json, report.md, figures/"),
    period_s: float = typer.Option(0.1, "--period-s", min=0.001, max=10.0, help="the monitor's period"),
) -> None:
    """Run a parameter set's real-time layer and monitor on recorded signals, open loop (as in shadow mode)."""
    from ocm.jobs.replay import ReplayError, replay_file
    from ocm.store.tables import RecordFileError

    try:
        replay_file(record, params, out, period_s=period_s)
    except (ReplayError, RecordFileError) as e:
        _fail_input(str(e))
    typer.echo((out / "report.md").read_text())


@app.command()
def design(
    config: Path = typer.Argument(..., help="experiment config: [nominal] is the model, [ocm] the method and envelope"),
    out: Path = typer.Option(..., "--out", help="the parameter set to write (JSON)"),
    identification: Optional[Path] = typer.Option(None, "--identification", help="identification.json of `ocm identify`: its estimates replace [nominal]'s"),
    w2_deadband: Optional[bool] = typer.Option(None, "--w2-deadband/--no-w2-deadband", help="a deadband of half the "
                                               "[sensors] w2 quantum on the observer's w2 correction, as deep as the "
                                               "dead-zone condition allows (default: [ocm] w2_deadband)"),
) -> None:
    """Design a parameter set for a model (the config's, or an identified one)."""
    from cognitive.identify import IdentificationError
    from ocm.config import ConfigError
    from ocm.jobs.design import design_file
    from ocm.plugins import PluginError

    import warnings

    from cognitive.design import DampingInfeasibleWarning

    try:
        cfg, search_path = _load(config)
        with warnings.catch_warnings():  # said once, in the document and on stderr below
            warnings.simplefilter("ignore", DampingInfeasibleWarning)
            doc = design_file(cfg, out, identification, search_path, w2_deadband=w2_deadband)
    except (ConfigError, IdentificationError, PluginError) as e:
        _fail_input(str(e))
    typer.echo(json.dumps(doc, indent=2))
    if "warning" in doc:
        typer.echo(f"warning: {doc['warning']}", err=True)


@app.command("export-c")
def export_c(
    params: Path = typer.Option(..., "--params", help="parameter set (JSON, as written to paramsets/<id>.json)"),
    out: Path = typer.Option(..., "--out", help="folder for ocm_rt.h, ocm_rt.c and export_report.json"),
    real: str = typer.Option("double", "--real", help="double or float"),
    w2_jitter: int = typer.Option(0, "--w2-jitter-samples", help="ticks a wheel-speed frame may arrive after the CAN delay "
                                  "(the module then compares a late frame of known age, input w2_age, with the estimate of its age)"),
    no_report: bool = typer.Option(False, "--no-report", help="skip compiling and timing the module"),
) -> None:
    """Export the real-time layer with a parameter set as a C99 module (one .c, one .h)."""
    from controller import export_c as ex
    from ocm.store.files import ParameterSetFileError, read_parameter_set

    if real not in ("double", "float"):
        _fail_input(f"--real must be 'double' or 'float', got {real!r}")
    if w2_jitter < 0:
        _fail_input(f"--w2-jitter-samples must be >= 0, got {w2_jitter}")
    try:
        ps = read_parameter_set(params)
    except ParameterSetFileError as e:
        _fail_input(str(e))
    h, c = ex.export_c(ps, out, real, w2_jitter)
    rep = {"parameter_set": ps.id, "header": str(h), "source": str(c), "w2_jitter_samples": w2_jitter}
    if not no_report:
        rep |= ex.report(out)
    (out / "export_report.json").write_text(json.dumps(rep, indent=2))
    typer.echo(json.dumps(rep, indent=2))


def _warning_line(message, category, filename, lineno, line=None) -> str:
    """A warning as the command line says it: its message, not the library line that raised it."""
    return f"warning: {message}\n"


def main() -> None:
    import warnings

    warnings.formatwarning = _warning_line
    try:
        app()
    except SystemExit:
        raise
    except Exception as e:  # an internal failure, not bad input
        typer.echo(f"internal error: {type(e).__name__}: {e}", err=True)
        sys.exit(1)


if __name__ == "__main__":  # pragma: no cover
    main()

