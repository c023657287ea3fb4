"""The ``voxcol`` command: run scenes, list them, benchmark. Nothing imports this module."""

from __future__ import annotations

import argparse
import sys


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="voxcol", description="Soft tissue against foreign bodies, on NVIDIA Warp.")
    p.add_argument("--version", action="store_true", help="print the voxcol and Warp versions")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("run", help="run a scene and write its frames to USD")
    r.add_argument("scene", help="a scene file (.toml) or the name of a bundled scene (see `voxcol scenes`)")
    r.add_argument("-o", "--output", metavar="OUT.usd", help="USD output (.usd, .usda, .usdc); default <scene>.usdc")
    r.add_argument("--frames", type=int, metavar="N", help="frames to simulate (default: the scene's)")
    r.add_argument("--device", metavar="DEVICE", help="Warp device, e.g. cpu or cuda:0 (default: the scene's)")
    r.add_argument("--metrics", metavar="OUT.csv", help="per-frame metrics CSV (default: beside the USD)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key by its dotted path, e.g. --set simulation.frames=10 (repeatable)")
    r.add_argument("--plot", metavar="OUT.png", help="plot the metrics over time (needs matplotlib: pip install voxcol[plot])")
    r.add_argument("--render", metavar="OUT.png", help="draw a frame: the deformed surfaces cut at the mid-plane, "
                   "coloured, and the mid-plane section of every body (needs matplotlib)")
    r.add_argument("--render-frame", type=int, metavar="N", help="the frame --render draws (default: the last written)")
    r.add_argument("--render-color", choices=["pressure", "displacement"], default="pressure",
                   help="what --render colours the surfaces by (default: contact pressure)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no summary")

    sw = sub.add_parser("sweep", help="run a scene over a grid of scene keys on Dask, with results tables and a "
                                      "comparison plot (pip install 'voxcol[sweep]')")
    sw.add_argument("scene", help="a scene file (.toml) or the name of a bundled scene")
    sw.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a scene key (dotted path, as --set) and its values; repeat for a product of grids")
    sw.add_argument("--out", default="sweep", metavar="DIR", help="output folder (default: ./sweep)")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786 "
                                                           "(default: a LocalCluster on this machine)")
    sw.add_argument("--workers", type=int, metavar="N", help="local workers (default: the cores, at most the cases)")
    sw.add_argument("--threads", type=int, metavar="N", help="threads of each run (default: the cores over the "
                                                             "local workers; 1 on a --scheduler cluster)")
    sw.add_argument("--frames", type=int, metavar="N", help="frames of each case (default: the scene's)")
    sw.add_argument("--device", metavar="DEVICE", help="Warp device of the runs, e.g. cuda (default: the scene's)")
    sw.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scene key in every case (repeatable)")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    sub.add_parser("scenes", help="list the bundled scenes")

    v = sub.add_parser("validate", help="compare the lattice with a published solution")
    v.add_argument("what", choices=["indentation"],
                   help="indentation: a flat punch on a bonded layer against Sneddon with Hayes' correction")
    v.add_argument("--spacings", default="0.005,0.0033,0.0025", help="lattice spacings [m], comma separated")
    v.add_argument("--rule", choices=["line", "surface"], default="line",
                   help="the punch's contact rule: line (the paper's, r = h) or surface (vertex-triangle, 0.2 mm)")
    v.add_argument("--integrator", choices=["explicit", "implicit", "quasi_static"],
                   help="explicit or implicit steps through ramps and holds, or quasi_static: each depth solved to "
                        "equilibrium (default: explicit for line, quasi_static for surface)")

    b = sub.add_parser("bench", help="benchmarks that print their numbers and ratios")
    b.add_argument("what", choices=["collision", "step", "scaling", "peer", "implicit", "soak", "sweep"],
                   help="collision: VoxelDetector vs HashGrid vs brute force; step: the full cylinder_press substep "
                        "per stage at ~20k and ~50k vertices, 1 thread and all cores; scaling: ~10k to ~300k "
                        "vertices (add 1000000 to --sizes); peer: the same press in Newton; implicit: explicit vs "
                        "implicit on both scenes and the quasi-static mode (reaction force, fill volume, CG "
                        "iterations, real-time factors; "
                        "--frames, --substeps); soak: a long run of a small scene, memory, handles and output "
                        "size every --every frames, fails unless memory stays flat (--frames, --scene); sweep: the --grid "
                        "cases of --scene run one after another and through voxcol sweep on a LocalCluster, both "
                        "wall times and the ratio (--frames, --set, --workers, --threads of the serial runs)")
    b.add_argument("--frames", type=int, default=None, help="implicit: cylinder_press frames (default: its whole "
                                                            "run); soak: frames to run (default 10000)")
    b.add_argument("--scene", default=None, help="soak: a scene file or bundled name (default: a small press, "
                                                 "3 mm down and up once a second)")
    b.add_argument("--every", type=int, default=1000, help="soak: frames between reports")
    b.add_argument("--substeps", default="3,2",
                   help="implicit: comma separated implicit substeps per frame to compare with explicit")
    b.add_argument("--sizes", default=None,
                   help="comma separated: point counts (collision, default 10000,100000,1000000) or vertex "
                        "counts (scaling, default 10000,30000,100000,300000)")
    b.add_argument("--repeats", type=int, default=None, help="timed runs per case (the median is shown; "
                                                                 "default 5, sweep 1)")
    b.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...", help="sweep: as voxcol sweep")
    b.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="sweep: override a scene key in every case")
    b.add_argument("--workers", type=int, default=None, help="sweep: local workers (default as voxcol sweep)")
    b.add_argument("--threads", type=int, default=0, help="threads of the threaded runs (step, scaling, peer); "
                                                          "0 = all cores")
    b.add_argument("--no-fill", action="store_true", help="implicit: skip implant_inflate's comparison")
    b.add_argument("--no-quasi-static", action="store_true", help="implicit: skip the quasi-static runs")
    b.add_argument("--cache", default=None, metavar="FILE",
                   help="implicit: a JSON file with the explicit press reference's forces (docs/bench/"
                        "press_explicit_line_rule.json): reused when it holds the same --frames, else written")
    b.add_argument("--device", default="cpu")
    return p


def _quiet_warp():
    """Initialise Warp without its greeting, and without the native warning that no
    CUDA driver exists (a CPU machine is a normal place to run voxcol). Anything else
    Warp prints while starting is passed on to stderr."""
    import os
    import tempfile

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    for line in text.splitlines():
        if "Could not find or load the NVIDIA CUDA driver" not in line:
            print(line, file=sys.stderr)


def _error(message: str) -> int:
    print(f"voxcol: error: {message}", file=sys.stderr)
    return 2


def cmd_scenes() -> int:
    _quiet_warp()
    from .scene import bundled_scenes, load_scene

    for name, path in sorted(bundled_scenes().items()):
        print(f"{name:<20} {load_scene(path).description}")
    return 0


def cmd_run(args) -> int:
    _quiet_warp()
    from .runner import run_scene
    from .schema import SceneError
    from .usd_writer import OutputError

    if args.frames is not None and args.frames < 1:
        return _error(f"--frames: must be a positive integer, got {args.frames}")
    for option, wanted in (("--plot", args.plot), ("--render", args.render)):
        if wanted:
            try:
                import matplotlib  # noqa: F401
            except ImportError:
                return _error(f"{option} needs matplotlib: pip install 'voxcol[plot]'")
    if args.render_frame is not None and args.render_frame < 0:
        return _error(f"--render-frame: must be 0 or a positive integer, got {args.render_frame}")
    if args.render:
        from pathlib import Path

        from .runner import check_writable

        try:
            check_writable(Path(args.render), "--render")
            if args.render_frame is not None:  # a frame the run will not reach is refused before it starts
                from .scene import load_scene

                frames = args.frames or load_scene(args.scene, args.overrides).simulation["frames"]
                if args.render_frame > frames:
                    return _error(f"--render-frame: the run writes frames 0..{frames}, got {args.render_frame}")
        except SceneError as e:
            return _error(str(e))
    try:
        result = run_scene(args.scene, usd=args.output, metrics=args.metrics, frames=args.frames, device=args.device,
                           overrides=args.overrides, progress=not args.quiet and sys.stderr.isatty())
    except (SceneError, OutputError) as e:
        return _error(str(e))
    if args.plot and result.metrics:
        from .plot import plot_metrics

        plot_metrics(result.metrics, args.plot, title=result.scene.name)
    if args.render:
        frame = args.render_frame
        if frame is not None and frame > result.frames:  # it stopped early
            print(f"voxcol: warning: --render-frame {frame}: the run ({result.status}) wrote frames 0..{result.frames};"
                  f" drawing frame {result.frames}", file=sys.stderr)
            frame = result.frames
        from .render import render

        try:
            render(result.usd_path, args.render, frame=frame, color=args.render_color,
                   title=result.scene.name)
        except OSError as e:
            return _error(f"cannot write --render {args.render!r}: {e.strerror or e}")
    if not args.quiet or result.exit_code:
        print(result.summary(), file=sys.stderr if result.exit_code else sys.stdout)
    return result.exit_code


def cmd_sweep(args) -> int:
    import signal

    from .schema import SceneError

    try:
        from .sweep import SweepError, run_sweep
        import distributed, pandas, pyarrow  # noqa: F401,E401
    except ImportError as e:
        return _error(f"sweep needs dask[distributed], pandas and pyarrow ({e.name} is missing): "
                      "pip install 'voxcol[sweep]'")
    if args.frames is not None and args.frames < 1:
        return _error(f"--frames: must be a positive integer, got {args.frames}")

    def on_term(signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    _quiet_warp()  # every case's world is built here once, unrun, for the checks made at build time
    try:
        result = run_sweep(args.scene, args.grid, out=args.out, scheduler=args.scheduler, workers=args.workers,
                           threads=args.threads, frames=args.frames, device=args.device, overrides=args.overrides,
                           progress=not args.quiet and sys.stderr.isatty(),
                           log=None if args.quiet else lambda line: print(f"voxcol sweep: {line}", flush=True))
    except (SceneError, SweepError) as e:
        return _error(str(e))
    except KeyboardInterrupt:
        print(f"voxcol sweep: interrupted; run it again to resume ({args.out}/manifest.json)", file=sys.stderr)
        return 130
    ok = sum(r["status"] == "completed" for r in result.results.values())
    print(f"voxcol sweep: {ok} of {len(result.cases)} cases completed ({len(result.skipped)} already), wall time "
          f"{result.wall_time:.1f} s; tables {result.out}/results.parquet, {result.out}/summary.parquet, plot "
          f"{result.out}/comparison.png")
    return result.exit_code


def cmd_bench(args) -> int:
    _quiet_warp()
    sizes = None
    if args.sizes is not None:
        try:
            sizes = tuple(int(s) for s in args.sizes.split(","))
        except ValueError:
            return _error(f"--sizes: expected comma-separated integers, got {args.sizes!r}")
    if args.what == "implicit":
        if args.device != "cpu":
            return _error(f"--device: bench implicit runs on the CPU only, got {args.device!r}")
        if args.frames is not None and args.frames < 1:
            return _error(f"--frames: must be a positive integer, got {args.frames}")
        try:
            substeps = tuple(int(s) for s in args.substeps.split(","))
        except ValueError:
            return _error(f"--substeps: expected comma-separated integers, got {args.substeps!r}")
        if not substeps or min(substeps) < 1:
            return _error(f"--substeps: each must be a positive integer, got {args.substeps!r}")
        from .bench import implicit as bench_implicit

        bench_implicit.run(frames=args.frames, substeps=substeps, fill=not args.no_fill,
                           quasi_static=not args.no_quasi_static, cache=args.cache)
        return 0
    if args.what == "soak":
        return _bench_soak(args)
    if args.what == "sweep":
        return _bench_sweep(args)
    if args.repeats is None:
        args.repeats = 5
    if args.what == "collision":
        if args.repeats < 5:  # bench_collision.run's own bound, refused here in one line
            return _error(f"--repeats: bench collision shows the median of at least 5 runs, got {args.repeats}")
        from .bench import collision as bench_collision

        bench_collision.run(sizes=sizes or (10_000, 100_000, 1_000_000), repeats=args.repeats, device=args.device)
        return 0
    if args.device != "cpu":
        return _error(f"--device: bench {args.what} runs on the CPU only, got {args.device!r}")
    if args.repeats < 3:
        return _error(f"--repeats: must be at least 3, got {args.repeats}")
    if args.threads < 0:
        return _error(f"--threads: must be 0 (all cores) or positive, got {args.threads}")
    if args.what == "step":
        from .bench.step import bench_step

        bench_step(repeats=args.repeats, threads=args.threads)
    elif args.what == "scaling":
        from .bench.scaling import bench_scaling

        bench_scaling(sizes=sizes, repeats=args.repeats, threads=args.threads)
    else:
        from .bench.peer import bench_peer

        bench_peer(repeats=args.repeats, threads=args.threads)
    return 0


def _bench_sweep(args) -> int:
    from .schema import SceneError

    try:
        from .bench.sweep import bench_sweep
        from .sweep import SweepError
        import distributed, pandas, pyarrow  # noqa: F401,E401
    except ImportError as e:
        return _error(f"bench sweep needs dask[distributed], pandas and pyarrow ({e.name} is missing): "
                      "pip install 'voxcol[sweep]'")
    if not args.scene:
        return _error("--scene: bench sweep needs a scene file or bundled name")
    for name, value, low in (("--frames", args.frames, 1), ("--repeats", args.repeats, 1), ("--workers", args.workers, 1),
                             ("--threads", args.threads, 0)):
        if value is not None and value < low:
            return _error(f"{name}: must be at least {low}, got {value}")
    try:
        bench_sweep(args.scene, args.grid, overrides=args.overrides, frames=args.frames, workers=args.workers,
                    threads=args.threads, repeats=args.repeats or 1)
    except (SceneError, SweepError) as e:
        return _error(str(e))
    except RuntimeError as e:
        return _error(f"bench sweep: {e}") - 1  # a case failed: exit 1
    return 0


def _bench_soak(args) -> int:
    from .bench import soak
    from .schema import SceneError
    from .usd_writer import OutputError

    frames = soak.DEFAULT_FRAMES if args.frames is None else args.frames
    if frames < 2:
        return _error(f"--frames: bench soak needs at least 2 frames, got {frames}")
    if args.every < 1:
        return _error(f"--every: must be a positive integer, got {args.every}")
    try:
        result = soak.soak(args.scene, frames=frames, every=args.every, device=args.device)
    except (SceneError, OutputError) as e:
        return _error(str(e))
    return 0 if result.flat else 1


def cmd_validate(args) -> int:
    _quiet_warp()
    from .bench import validation

    try:
        spacings = tuple(float(s) for s in args.spacings.split(","))
    except ValueError:
        return _error(f"--spacings: expected comma-separated numbers [m], got {args.spacings!r}")
    if not all(0.0 < h <= 0.005 for h in spacings):
        return _error(f"--spacings: each must be in (0, 0.005] m (the punch radius is 10 mm), got {args.spacings!r}")
    try:
        validation.run(spacings=spacings, rule=args.rule, integrator=args.integrator)
    except RuntimeError as e:  # a load step that did not settle: its spacing, depth and net force
        print(f"voxcol: validate: {e}", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.version:
        import warp as wp

        from . import __version__

        print(f"voxcol {__version__}, warp {wp.config.version}")
        return 0
    if args.command == "run":
        return cmd_run(args)
    if args.command == "sweep":
        return cmd_sweep(args)
    if args.command == "scenes":
        return cmd_scenes()
    if args.command == "bench":
        return cmd_bench(args)
    if args.command == "validate":
        return cmd_validate(args)
    _parser().print_help()
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
