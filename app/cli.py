"""The ``tsmap`` command line. Only the CLI knows flags; it builds an AppConfig and calls app/.

Every user error is a TsmapError: printed on one line, exit code 2; tracebacks with --debug.
Heavy modules are imported inside the commands so ``tsmap --help`` stays fast.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

app = typer.Typer(
    name="tsmap",
    help="Dense 3D maps from stereo video: TemporalStereo depth, on-the-fly poses, TSDF "
    "fusion, a live Rerun view.",
    add_completion=False,
    no_args_is_help=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}


def _version(value: bool) -> None:
    if value:
        from tsmap import __version__

        typer.echo(f"tsmap {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Dense 3D maps from stereo video."""


def _debug_option():
    return typer.Option(False, "--debug", help="Show tracebacks of errors.")


def _topic_option(side: str):
    return typer.Option(None, f"--{side}-topic", help=f"A bag's {side} image topic (default: "
                        "found by name, left/right, cam0/cam1, infra1/infra2).")


@app.command()
def run(
    source: str = typer.Argument("synthetic", help="Dataset folder, KITTI raw drive name, or "
                                 "'synthetic' (the embedded demo)."),
    out: Path | None = typer.Option(None, "--out", help="Run folder (default runs/<time>)."),
    frames: int | None = typer.Option(None, "--frames", help="Number of frames to process."),
    start: int = typer.Option(0, "--start", help="First frame (position in the sequence)."),
    pose: str = typer.Option("vo", "--pose", help="vo | kiss | vo+kiss | gt | identity | "
                             "file:PATH"),
    depth: str = typer.Option("auto", "--depth", help="temporalstereo | sgbm | gt | auto "
                              "(temporalstereo when --weights are given, else sgbm; the "
                              "bundled weights run only with --depth temporalstereo)."),
    weights: Path | None = typer.Option(None, "--weights", help="TemporalStereo weights: a "
                                           "tsmap checkpoint or the authors' .ckpt."),
    mode: str = typer.Option("temporal", "--mode", help="temporal | single (network state "
                             "off, for comparison)."),
    viewer: str = typer.Option("none", "--viewer", help="none | save | spawn | connect | serve"),
    viewer_url: str | None = typer.Option(None, "--viewer-url", help="URL for --viewer "
                                             "connect."),
    voxel: float | None = typer.Option(None, "--voxel", help="TSDF voxel size (m)."),
    max_depth: float | None = typer.Option(None, "--max-depth", help="Depth range used for "
                                              "fusion and odometry (m)."),
    save_disparity: bool = typer.Option(False, "--save-disparity", help="Write "
                                        "disparity/NNNNNN.png (uint16, x256)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    precision: str = typer.Option("auto", "--precision", help="Network precision: auto | "
                                  "fp32 | bf16 (auto: bf16 on a CPU with AMX/AVX512-BF16 or a "
                                  "bf16 GPU, else fp32)."),
    adapt: bool = typer.Option(False, "--adapt", help="Adapt TemporalStereo to the video "
                               "while mapping (self-supervised; the adapted weights are saved "
                               "in the run folder as adapted.pt)."),
    loop: str = typer.Option("auto", "--loop", help="on | off | auto: close loops (place "
                             "recognition, a pose graph, the map rebuilt at the corrected "
                             "poses); auto: on for the odometry pose sources vo, kiss, "
                             "vo+kiss."),
    config: Path | None = typer.Option(None, "--config", help="YAML config file."),
    settings: list[str] | None = typer.Option(None, "--set", help="section.key=value, any "
                                              "config setting (repeatable; wins over --config "
                                              "and the flags), e.g. --set tsdf.voxel_size=0.05."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Allow writing into an existing "
                                   "folder."),
    resume: Path | None = typer.Option(None, "--resume", help="Continue an interrupted run."),
    data_root: list[str] | None = typer.Option(None, "--data-root", help="Where to look up "
                                                  "drive names (repeatable; also TSMAP_DATA)."),
    left_topic: str | None = _topic_option("left"),
    right_topic: str | None = _topic_option("right"),
    debug: bool = _debug_option(),
) -> None:
    """Map a stereo sequence: poses, depth, TSDF fusion, exports, metrics."""
    _state["debug"] = debug
    from .config import build_run_config
    from .pipeline import resume_run, run_mapping

    if resume is not None:
        summary = resume_run(resume, viewer=viewer if viewer != "none" else None,
                             viewer_url=viewer_url)
    else:
        cfg = build_run_config(
            source=source, frames=frames, start=start, pose=pose, depth=depth,
            weights=weights, mode=mode, viewer=viewer, viewer_url=viewer_url, voxel=voxel,
            max_depth=max_depth, save_disparity=save_disparity, device=device,
            config_file=config, data_roots=data_root, precision=precision, adapt=adapt,
            overrides=settings, left_topic=left_topic, right_topic=right_topic, loop=loop,
        )
        summary = run_mapping(cfg, out=out, overwrite=overwrite)
    if summary.status != "complete":
        raise typer.Exit(code=130 if summary.status == "interrupted" else 1)


_BATCH_NOT_RUN_OPTIONS = ("source", "out", "resume", "debug")
"""Parameters of ``run`` that ``batch`` does not take over (it has its own --out; SOURCES
replace SOURCE; resuming is automatic)."""
_RESUME_OPTIONS = ("viewer", "viewer_url")
"""The ``run`` options a resumed drive still takes (the rest come from its config.yaml)."""


def _shared_run_parameters() -> list:
    import inspect

    params = inspect.signature(run, eval_str=True).parameters.values()
    return [p for p in params if p.name not in _BATCH_NOT_RUN_OPTIONS]


def _as_run_argv(name: str, value, info) -> list[str] | None:
    """``tsmap run`` arguments of one option value; None where it is the default."""
    if value is None or value == info.default or (isinstance(value, list) and not value):
        return None
    flag = info.param_decls[0]
    if isinstance(value, bool):
        return [flag] if value else None
    if name in ("weights", "config"):
        return [flag, str(Path(value).expanduser().resolve())]
    if name == "data_root":
        return [item for p in value for item in (flag, str(Path(p).expanduser().resolve()))]
    if isinstance(value, list):
        return [item for v in value for item in (flag, str(v))]
    if name == "pose" and str(value).startswith("file:"):
        return [flag, "file:" + str(Path(str(value)[5:]).expanduser().resolve())]
    return [flag, str(value)]


def batch(sources, out, workers, cpus_per_run, gpus_per_run, address, merge_recordings,
          debug, **run_options) -> None:
    """Map many drives at once on Ray, each one `tsmap run` into OUT/<drive name>/."""
    _state["debug"] = debug
    from .batch import collect_drives, run_batch
    from .config import build_run_config

    drives = collect_drives(list(sources or []))
    # The run options are checked once here, so a bad flag is one line, not a failed batch.
    check = {k: v for k, v in run_options.items() if k != "overwrite"}
    build_run_config(source="synthetic", viewer_url=check.pop("viewer_url"),
                     config_file=check.pop("config"), data_roots=check.pop("data_root"),
                     overrides=check.pop("settings"), **check)
    infos = {p.name: p.default for p in _shared_run_parameters()}
    argv = {name: _as_run_argv(name, value, infos[name]) for name, value in run_options.items()
            if name != "overwrite"}
    code = run_batch(
        drives, out,
        run_options=[a for a in argv.values() if a is not None],
        resume_options=[x for n in _RESUME_OPTIONS if argv.get(n) for x in argv[n]],
        overwrite=bool(run_options.get("overwrite")), workers=workers,
        cpus_per_run=cpus_per_run, gpus_per_run=gpus_per_run, address=address,
        merge_recordings=merge_recordings, command=" ".join(["tsmap", *sys.argv[1:]]))
    if code:
        raise typer.Exit(code=code)


def _register_batch() -> None:
    """``batch`` takes its own options plus every option of ``run`` (the same definitions:
    flags, defaults and help are never written twice)."""
    import inspect

    def option(name: str, annotation, default, flag: str, help: str) -> inspect.Parameter:
        return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation,
                                 default=typer.Option(default, flag, help=help))

    own = [
        inspect.Parameter("sources", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                          annotation=list[str] | None, default=typer.Argument(
                              None, help="Dataset folders, bag files, KITTI raw drive names, "
                              "or list files (one source a line).", show_default=False)),
        option("out", Path, ..., "--out",
               "Batch folder: one run folder per drive, batch.csv, batch.md."),
        option("workers", int | None, None, "--workers", "Concurrent drives (default: what "
               "fits the cores, or the cluster's CPUs, at --cpus-per-run each)."),
        option("cpus_per_run", float, 1.0, "--cpus-per-run",
               "Ray CPUs per drive (also its thread count)."),
        option("gpus_per_run", float, 0.0, "--gpus-per-run",
               "Ray GPUs per drive (1: one drive per GPU)."),
        option("address", str | None, None, "--address", "Join this running Ray cluster "
               "(also RAY_ADDRESS); default: a local one for the batch."),
        option("merge_recordings", bool, False, "--merge-recordings", "With --viewer save: "
               "also OUT/batch.rrd, every drive's recording (its own recording id)."),
        inspect.Parameter("debug", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                          default=_debug_option()),
    ]
    shared = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in _shared_run_parameters()]
    params = own + shared
    batch.__signature__ = inspect.Signature(params)
    batch.__annotations__ = {p.name: p.annotation for p in params}
    app.command("batch")(batch)


_register_batch()


@app.command()
def view(
    run_dir: Path = typer.Argument(..., help="A tsmap run folder with a recording "
                                   "(recording.rrd, from --viewer save)."),
    spawn: bool = typer.Option(False, "--spawn/--serve", help="Open the desktop viewer, or "
                               "serve the web viewer on 127.0.0.1 until Ctrl-C (default)."),
    web_port: int = typer.Option(9090, "--web-port", help="Serve: the web viewer's HTTP port "
                                 "(0 picks a free one)."),
    grpc_port: int = typer.Option(9876, "--grpc-port", help="Serve: the gRPC port the page "
                                  "reads the recording from (0 picks a free one)."),
    debug: bool = _debug_option(),
) -> None:
    """Watch a saved run: its recording in the web viewer (served) or the desktop viewer."""
    _state["debug"] = debug
    from . import view as viewing

    if spawn:
        proc = viewing.spawn(run_dir)
        typer.echo(f"opened {run_dir / viewing.RECORDING} in the Rerun desktop viewer "
                   f"(pid {proc.pid})")
        return
    for name, port in (("--web-port", web_port), ("--grpc-port", grpc_port)):
        if not 0 <= port <= 65535:
            raise typer.BadParameter(f"{port} is not a port 0-65535", param_hint=name)

    def say(url: str) -> None:
        typer.echo(f"Rerun web viewer: open {url}")
        typer.echo(f"tsmap: serving {run_dir / viewing.RECORDING} until Ctrl-C", err=True)

    viewing.serve(run_dir, web_port=web_port, grpc_port=grpc_port, say=say)


@app.command()
def info(
    source: str = typer.Argument(..., help="Dataset folder, drive name or 'synthetic'."),
    data_root: list[str] | None = typer.Option(None, "--data-root"),
    left_topic: str | None = _topic_option("left"),
    right_topic: str | None = _topic_option("right"),
    debug: bool = _debug_option(),
) -> None:
    """Detected format, frame count, size, calibration, ground truth present."""
    _state["debug"] = debug
    from .datasets.detect import describe, open_sequence

    topics = {k: v for k, v in (("left_topic", left_topic), ("right_topic", right_topic)) if v}
    seq = open_sequence(source, data_roots=[Path(p) for p in data_root or []], **topics)
    typer.echo(describe(seq))


@app.command()
def synth(
    out: Path = typer.Argument(..., help="Folder to write (KITTI raw layout)."),
    frames: int | None = typer.Option(None, "--frames", help="Number of frames (default 30; "
                                      "block and orbit: set by --laps)."),
    scene: str = typer.Option("street", "--scene", help="street | handheld | block | orbit"),
    laps: int = typer.Option(1, "--laps", help="block, orbit: times round the loop."),
    revisit: str = typer.Option("same", "--revisit", help="block: same | other_lane | "
                                "reverse (how the laps after the first come back)."),
    size: str | None = typer.Option(None, "--size", help="HxW, e.g. 375x1242 (scene "
                                       "default when omitted)."),
    seed: int = typer.Option(0, "--seed"),
    debug: bool = _debug_option(),
) -> None:
    """Write a synthetic sequence with exact ground truth in KITTI raw layout."""
    _state["debug"] = debug
    from .synth import synth_command

    drive = synth_command(out=out, frames=frames, scene=scene, size=size, seed=seed, laps=laps,
                          revisit=revisit)
    n = len(list((drive / "image_02" / "data").glob("*.png")))
    typer.echo(f"wrote {n} frames to {drive}")


@app.command("eval")
def eval_cmd(
    run_dir: Path = typer.Argument(..., help="A tsmap run folder."),
    data_root: list[str] | None = typer.Option(None, "--data-root"),
    settings: list[str] | None = typer.Option(None, "--set", help="section.key=value over "
                                              "the run's config.yaml (repeatable), e.g. --set "
                                              "eval.lidar.range_max_m=40."),
    debug: bool = _debug_option(),
) -> None:
    """Metrics of a run against its source's ground truth (writes metrics.json, report.md)."""
    _state["debug"] = debug
    from .evaluate import evaluate_run

    report = evaluate_run(run_dir, data_roots=[Path(p) for p in data_root or []],
                          overrides=settings)
    typer.echo(report)


@app.command()
def bench(
    size: str = typer.Option("375x1242", "--size", help="HxW of the frames."),
    frames: int = typer.Option(10, "--frames", help="Frames to time per stage."),
    depth: str = typer.Option("sgbm", "--depth", help="Depth method to time in the pipeline."),
    network: str = typer.Option("full", "--network", help="TemporalStereo config to count and "
                                "time: full | small | none."),
    pose: str = typer.Option("vo", "--pose"),
    source: str = typer.Option("synthetic", "--source", help="Sequence whose frames the "
                               "pipeline is timed on (default: the synthetic street at --size)."),
    precision: str = typer.Option("auto", "--precision", help="Network precision: auto | fp32 "
                                  "| bf16 (a bf16 network is timed beside fp32)."),
    debug: bool = _debug_option(),
) -> None:
    """Per-stage timings, the machine's matmul ceiling, network parameters and MACs."""
    _state["debug"] = debug
    from .bench import run_bench

    typer.echo(run_bench(size=size, frames=frames, depth=depth, network=network, pose=pose,
                         source=source, precision=precision))


@app.command()
def train(
    out: Path = typer.Option(Path("runs/train"), "--out", help="Training folder."),
    network: str = typer.Option("small", "--network", help="full | small | tiny"),
    data: list[str] | None = typer.Option(None, "--data", help="'synthetic' or a dataset "
                                          "folder / drive name (repeatable)."),
    teacher: str = typer.Option("none", "--teacher", help="Labels for data without ground "
                                "truth: none | sgbm | dir:PATH (disparity PNGs)."),
    steps: int = typer.Option(1000, "--steps"),
    batch: int = typer.Option(2, "--batch"),
    crop: str = typer.Option("192x448", "--crop", help="HxW training crop (multiples of 32)."),
    window: int = typer.Option(4, "--window", help="Temporal window W."),
    single_fraction: float = typer.Option(0.5, "--single-fraction", help="Share of steps "
                                          "trained single-pair first."),
    lr: float = typer.Option(1e-3, "--lr"),
    init: Path | None = typer.Option(None, "--init", help="Start from these weights."),
    val_kitti: str | None = typer.Option(None, "--val-kitti", help="KITTI raw drive for "
                                         "validation against Velodyne."),
    val_every: int = typer.Option(250, "--val-every"),
    ckpt_every: int = typer.Option(250, "--ckpt-every"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    precision: str = typer.Option("auto", "--precision", help="auto | fp32 | bf16 (bf16 "
                                  "autocast steps, fp32 master weights; auto: bf16 where the "
                                  "CPU/GPU has it natively)."),
    config: Path | None = typer.Option(None, "--config", help="YAML TrainConfig (flags win)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out."),
    debug: bool = _debug_option(),
) -> None:
    """Train or fine-tune TemporalStereo (single-pair, then temporal windows)."""
    _state["debug"] = debug
    from .train import build_train_config
    from .train import train as run_training

    cfg = build_train_config(config_file=config, network=network, data=data, teacher=teacher,
                             steps=steps, batch=batch, crop=crop, window=window,
                             single_fraction=single_fraction, lr=lr, init=init,
                             val_kitti=val_kitti, val_every=val_every, ckpt_every=ckpt_every,
                             seed=seed, device=device, precision=precision)
    from rich.console import Console

    result = run_training(cfg, out, resume=resume, console=Console(stderr=True))
    typer.echo(f"weights: {out / 'last.pt'}")
    for key, value in result.items():
        if key.endswith("_epe"):
            typer.echo(f"  {key}: {value:.3f} px")


def main(argv: list[str] | None = None) -> int:
    """Console entry point: one line per error, never a traceback unless --debug.

    Bad input (TsmapError) and usage errors exit with 2. An internal error (a bug) exits
    with 1: during a run, the run is saved as partial and its folder holds crash.log; any
    other internal error's traceback goes to a crash log in the temporary folder.
    """
    from tsmap.core import TsmapError
    from tsmap.core.allocator import tune_allocator

    _state["debug"] = False
    tune_allocator()  # before the first large tensor; TSMAP_ALLOCATOR=system opts out
    try:
        # Without standalone mode click returns an Exit's code instead of raising it.
        result = app(args=argv, standalone_mode=False)
    except TsmapError as exc:
        if _state["debug"]:
            raise
        typer.echo(f"tsmap: error: {exc}", err=True)
        return exc.exit_code
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort as exc:
        if isinstance(exc.__cause__, EOFError):
            # click turns an EOFError raised anywhere in a command into Abort: a read that
            # ran out of data (an empty or truncated file) is an error, not a Ctrl-C.
            if _state["debug"]:
                raise exc.__cause__ from None
            return _internal_error(exc.__cause__)
        typer.echo("tsmap: interrupted", err=True)
        return 130
    except typer.TyperException as exc:
        # Usage errors (unknown option, bad value): one line, like every other user error.
        message = exc.format_message()
        typer.echo(f"tsmap: error: {message}", err=True)
        return 2
    except KeyboardInterrupt:
        typer.echo("tsmap: interrupted", err=True)
        return 130
    except Exception as exc:
        if _state["debug"]:
            raise
        return _internal_error(exc)
    return result if isinstance(result, int) else 0


def _internal_error(exc: Exception) -> int:
    """One line for a bug: what failed and where its traceback was written; exit code 1."""
    from .runfolder import RunFailed

    if isinstance(exc, RunFailed):
        typer.echo(f"tsmap: {exc}", err=True)
        return exc.exit_code
    import tempfile
    import traceback

    what = f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__
    try:
        with tempfile.NamedTemporaryFile("w", prefix="tsmap-crash-", suffix=".log",
                                         delete=False) as fh:
            fh.write(f"command: {' '.join(sys.argv)}\n\n")
            fh.write("".join(traceback.format_exception(exc)))
        where = f"traceback in {fh.name}"
    except OSError:
        where = "rerun with --debug for the traceback"
    typer.echo(f"tsmap: internal error ({what}); {where}", err=True)
    return 1


if __name__ == "__main__":
    sys.exit(main())
