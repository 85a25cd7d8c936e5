"""The ``jflex`` command line: ``jflex reproduce --out DIR`` (the main job), ``jflex tune --out DIR``, ``jflex sweep --out DIR``, ``jflex schedule --out DIR``."""

from __future__ import annotations

import argparse
import os
import sys
import time

from ..batch import FolderInUseError, add_process_arguments, folder_lock, initialize_from_arguments


def check_output_folder(path: str) -> str:
    """Create ``path`` (with its parents) and check that files can be written there, before any computation.

    Arguments:
        path: the output folder.

    Returns:
        The path.

    Raises:
        ValueError: ``path`` is an existing file, or cannot be created or written to (the message names it).
    """
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"--out {path!r} is an existing file, not a folder")
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".jflex-write-test-{os.getpid()}")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as exc:
        raise ValueError(f"--out {path!r} cannot be written to: {exc.strerror or exc}") from None
    return path


def _reproduce(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from . import _model_report as _report

    start = time.perf_counter()
    sections: dict = {}
    parts: list[str] = []
    print("jflex reproduce: model (Section 2) ...", flush=True)
    sections["model"] = _report.model_section()
    parts.append(_report.model_markdown(sections["model"]))

    from . import _design_report, _sim_report

    print("jflex reproduce: fast design on the printed matrices (Section 3-4, Fig. 2) ...", flush=True)
    t0 = time.perf_counter()
    sections["paper_fast_design"] = _design_report.paper_fast_design_section(quick=args.quick)
    _design_report.write_fig2(args.out, sections["paper_fast_design"])
    parts.append(_report.design_markdown(sections["paper_fast_design"]))
    print(f"  done in {time.perf_counter() - t0:.1f} s", flush=True)

    print("jflex reproduce: closed-loop simulations (Section 4, Fig. 3-8) ...", flush=True)
    t0 = time.perf_counter()
    # with --tune the simulation and tuning sections share the fast designs (computed once here)
    designs = _sim_report.default_designs(quick=args.quick) if args.tune else None
    sections["simulation"] = _sim_report.simulation_section(
        args.out, quick=args.quick, progress=not args.no_progress, designs=designs
    )
    parts.append(_sim_report.simulation_markdown(sections["simulation"]))
    print(f"  done in {time.perf_counter() - t0:.1f} s", flush=True)

    if args.tune:
        _tuning_sections(args, sections, parts, designs)

    sections["wall_time_s"] = time.perf_counter() - start
    json_path, md_path = _report.write_report(args.out, sections, parts)
    print(f"wrote {json_path} and {md_path} in {sections['wall_time_s']:.1f} s")
    return 0


def _tuning_sections(args, sections: dict, parts: list[str], designs=None) -> None:
    """The issue's identification and tuning sections of report.json (``jflex tune``, ``jflex reproduce --tune``)."""
    from . import _identify_report, _tune_report

    print("jflex tune: identifying the arm from the paper's printed numbers ...", flush=True)
    t0 = time.perf_counter()
    sections["identification"] = _identify_report.identification_section()
    parts.append(_identify_report.identification_markdown(sections["identification"]))
    print(f"  done in {time.perf_counter() - t0:.1f} s", flush=True)
    print("jflex tune: tuning the fast gains through the simulation ...", flush=True)
    t0 = time.perf_counter()
    sections["tuning"] = _tune_report.tuning_section(
        args.out, quick=args.quick, progress=not args.no_progress, designs=designs, scipy=getattr(args, "scipy", False)
    )
    parts.append(_tune_report.tuning_markdown(sections["tuning"]))
    print(f"  done in {time.perf_counter() - t0:.1f} s", flush=True)


def _tune(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from . import _model_report as _report

    start = time.perf_counter()
    sections: dict = {}
    parts: list[str] = []
    _tuning_sections(args, sections, parts)
    sections["wall_time_s"] = time.perf_counter() - start
    json_path, md_path = _report.write_report(args.out, sections, parts)
    print(f"wrote {json_path} and {md_path} in {sections['wall_time_s']:.1f} s")
    return 0


def _sweep(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from ..batch import finish_run_record, is_main_process, nominal_designs, start_run_record
    from ._sweep_report import sweep_command

    start = time.perf_counter()
    which = ("full_state", "compensator") if args.design == "both" else (args.design,)
    # a rerun of this folder with other options is refused here, before any design
    start_run_record(args.out, "sweep", {"n_q2": args.n_q2, "quick": args.quick, "designs": list(which),
                                         "chunk_size": args.chunk_size})
    designs = nominal_designs(which=which, progress=not args.no_progress and is_main_process())
    out = sweep_command(args.out, n_q2=args.n_q2, quick=args.quick, designs=designs, chunk_size=args.chunk_size,
                        progress=not args.no_progress and is_main_process())
    finish_run_record(args.out, "sweep", [out["csv"], out["plot"], out["summary"]])
    if is_main_process():
        print(f"wrote {out['csv']}, {out['plot']} and {out['summary']} in {time.perf_counter() - start:.1f} s")
    return 0


def _schedule(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from ..batch import is_main_process
    from ._schedule_report import schedule_command

    start = time.perf_counter()
    out = schedule_command(args.out, n_grid=args.grid, quick=args.quick, progress=not args.no_progress,
                           multi_model=not args.no_multi_model)
    if is_main_process():  # process 0 wrote the files; the others only computed
        print(f"wrote {out['csv']}, {out['json']}, {out['markdown']} and {len(out['plots'])} figures in "
              f"{time.perf_counter() - start:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jflex`` console script."""
    parser = argparse.ArgumentParser(prog="jflex", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="reproduce the paper: report.json, report.md and the figures")
    rep.add_argument("--out", required=True, help="output folder")
    rep.add_argument("--quick", action="store_true", help="reduced run for smoke use")
    rep.add_argument("--no-progress", action="store_true", help="no progress bars")
    rep.add_argument("--tune", action="store_true", help="also tune the fast gains through the simulation "
                     "(the report's tuning section; minutes)")
    rep.set_defaults(func=_reproduce)
    tu = sub.add_parser("tune", help="identify the arm from the printed numbers and tune the fast gains through the "
                        "simulation: report.json (identification, tuning), figures")
    tu.add_argument("--out", required=True, help="output folder")
    tu.add_argument("--quick", action="store_true", help="reduced run for smoke use")
    tu.add_argument("--scipy", action="store_true", help="also time scipy L-BFGS-B with finite differences "
                    "over a scipy-integrated loop on a short problem (minutes; needs scipy)")
    tu.add_argument("--no-progress", action="store_true", help="no progress bars")
    tu.set_defaults(func=_tune)
    sw = sub.add_parser("sweep", help="robustness sweep of the q2 = 0 fast designs over q2 in [-pi, pi]")
    sw.add_argument("--out", required=True, help="output folder (sweep_q2.csv, plots; reruns resume)")
    sw.add_argument("--n-q2", type=int, default=361, help="number of q2 values (odd, so that q2 = 0 is one)")
    sw.add_argument("--quick", action="store_true", help="61 values of q2 (smoke run)")
    sw.add_argument("--no-progress", action="store_true", help="no progress output")
    sw.add_argument("--design", choices=("both", "full_state", "compensator"), default="both",
                    help="the q2 = 0 designs to sweep (full_state alone: no compensator design, seconds)")
    sw.add_argument("--chunk-size", type=int, default=64, help="q2 values per resumable chunk file")
    add_process_arguments(sw)
    sw.set_defaults(func=_sweep)
    sc = sub.add_parser("schedule", help="the certified gain schedule over the q2 circle: schedule.csv, "
                        "schedule.json, schedule.md, figures")
    sc.add_argument("--out", required=True, help="output folder")
    sc.add_argument("--grid", type=int, default=361, help="number of q2 values on [-pi, pi] (odd, so that q2 = 0 "
                    "is one)")
    sc.add_argument("--quick", action="store_true", help="9 values of q2 and a short multi-model run (smoke run)")
    sc.add_argument("--no-progress", action="store_true", help="no progress output")
    sc.add_argument("--no-multi-model", action="store_true", help="leave out the multi-model compensator and its "
                    "sweep beside the schedule")
    add_process_arguments(sc)  # --processes N --process-id I --coordinator HOST:PORT (docs/distributed.md)
    sc.set_defaults(func=_schedule)
    args = parser.parse_args(argv)
    if args.command == "sweep" and (args.n_q2 < 3 or args.n_q2 % 2 == 0):
        parser.error(f"--n-q2 must be odd and >= 3 (so that q2 = 0 is on the grid), got {args.n_q2}")
    if args.command == "schedule" and (args.grid < 3 or args.grid % 2 == 0):
        parser.error(f"--grid must be odd and >= 3 (so that q2 = 0 is on the grid), got {args.grid}")
    if args.command == "sweep" and args.chunk_size < 1:
        parser.error(f"--chunk-size must be >= 1, got {args.chunk_size}")
    try:
        check_output_folder(args.out)
        if hasattr(args, "coordinator"):  # a command with --processes (add_process_arguments): before any JAX call
            initialize_from_arguments(args)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        with folder_lock(args.out, command=f"jflex {args.command}"):
            return args.func(args)
    except FolderInUseError as exc:  # another run's folder: refused before any computation
        parser.error(str(exc))
    except OSError as exc:  # a write failed (full disk, read-only folder): the message names the file
        print(f"jflex {args.command}: error: {exc}; the run did not finish (files already written are whole, "
              "and a rerun resumes)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
