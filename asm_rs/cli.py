"""The ``asm-rs`` command.

    asm-rs run SCENE.toml --out DIR     run a scene into a run folder (progress on stderr)
    asm-rs run --resume DIR             continue a run from its last checkpoint
    asm-rs info DIR                     summary of a run folder
    asm-rs sweep SWEEP.toml --out DIR   every run of a sweep (again: skips finished runs,
                                        resumes unfinished ones); --scheduler ADDRESS for Dask
    asm-rs reproduce SWEEP.toml --out DIR   the sweep, then the seed's figures and exponent
    asm-rs reproduce --quick --out DIR      table (DIR/analysis, DIR/figures); --quick: 2D
    asm-rs thin DIR [--snapshots K]     keep each run's last K snapshots (what the analyses
                                        read), so that the folder fits in version control
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from ._asm_rs import __version__
from .errors import AsmError, InputError
from .runner import info, run_scene


def _run(a: argparse.Namespace) -> int:
    if a.resume is not None:
        if a.scene is not None or a.out is not None:
            sys.stderr.write("asm-rs run: --resume DIR takes no SCENE and no --out\n")
            return 2
        out = run_scene(None, a.resume, resume=True, progress=not a.quiet)
    else:
        if a.scene is None or a.out is None:
            sys.stderr.write("asm-rs run: give SCENE.toml --out DIR, or --resume DIR\n")
            return 2
        out = run_scene(a.scene, a.out, progress=not a.quiet)
    return _info_exit(out, strict=True)


def _thin(a: argparse.Namespace) -> int:
    from .sweeps import thin

    removed = thin(a.dir, a.snapshots)
    print(f"removed {removed['parts']} snapshot parts ({removed['bytes'] / 1e6:.1f} MB); each run keeps its last {a.snapshots} snapshots")
    return 0


def _sweep(a: argparse.Namespace) -> int:
    from .sweeps import Sweep, sweep

    try:
        t = sweep(Sweep.load(a.sweep), out=a.out, client=a.scheduler, processes=a.processes, progress=not a.quiet)
    except KeyboardInterrupt:
        sys.stderr.write(f"\ninterrupted: the runs in progress saved where they were; the same command resumes them "
                         f"(asm-rs info {a.out} shows where each stands)\n")
        return 130
    rows = t.to_pylist()
    if not a.quiet:
        for r in rows:
            where = " ".join(f"{k}={v}" for k, v in r.items() if k not in ("state", "strain", "collisions", "error", "wall_s", "skipped"))
            tail = f"  ({r['error']})" if r["error"] else ""
            n = "" if r["collisions"] is None else f"{r['collisions']:>9} collisions"
            print(f"{where:<32} {r['state']:<8} strain {r['strain']:<10.6g} {n}{tail}")
    return 0 if all(r["state"] == "done" for r in rows) else 1


def _reproduce(a: argparse.Namespace) -> int:
    from .analysis import to_markdown
    from .reproduce import analyse, reproduce

    if a.no_run:
        if not (Path(a.out) / "sweep.toml").is_file():
            raise InputError(f"invalid --out = {a.out!r}: no sweep.toml there; allowed with --no-run is a sweep folder")
        res = analyse(a.out, quick=a.quick)
    elif (a.sweep is None) != a.quick:
        sys.stderr.write("asm-rs reproduce: give SWEEP.toml or --quick\n")
        return 2
    else:
        res = reproduce(a.sweep, a.out, quick=a.quick, client=a.scheduler, processes=a.processes, progress=not a.quiet)
    if not a.quiet:
        if a.quick:
            from .reproduce import QUICK_CAVEAT

            print(f"{QUICK_CAVEAT[0].upper()}{QUICK_CAVEAT[1:]}: the exponents below come from it.\n")
        print(to_markdown(res["exponents"]))
        print(f"\ntables in {a.out}/analysis, figures in {a.out}/figures")
    return 0


def _info_exit(out: object, strict: bool = False) -> int:
    """Prints the summary of a run, or the table of a sweep's runs; the exit code is 1 for a
    failed run, and with ``strict`` for any run that did not end done or interrupted."""
    if (Path(str(out)) / "sweep.toml").is_file():
        return _sweep_info(Path(str(out)))
    d = info(out)  # type: ignore[arg-type]
    state = d["status"].get("state", "unknown")
    if not _quiet:
        print(_summary(d))
    return 1 if state == "failed" or (strict and state not in ("done", "interrupted")) else 0


def _sweep_info(out: object) -> int:
    from .analysis import to_markdown
    from .sweeps import sweep_info

    t = sweep_info(out)  # type: ignore[arg-type]
    rows = t.to_pylist()
    if not _quiet:
        print(to_markdown(t).rstrip())
        done = sum(r["state"] == "done" for r in rows)
        print(f"\n{done} of {len(rows)} runs done; {sum(r['cpu_hours'] for r in rows):.3g} core-hours (CPU) so far")
    return 1 if any(r["state"].startswith("failed") for r in rows) else 0


def _summary(d: dict[str, object]) -> str:
    scene = d["scene"]
    st: dict[str, object] = d["status"]  # type: ignore[assignment]
    s, e, r = scene.system, scene.ensemble, scene.run  # type: ignore[attr-defined]
    target = f"p* = {e.pressure:g}" if e.kind == "pressure" else f"phi = {e.phi:g}"
    lines = [
        f"scene: {s.dim}D, N = {s.n}, {s.sizes} (ratio {s.size_ratio:g}), seed {s.seed}, {target}",
        (f"state: {st.get('state', 'unknown')}{'' if st.get('state') == 'preparing' else ' while preparing'} ({st.get('stage', 'start')}, at strain "
         f"{float(st.get('strain', 0.0)):.6g} of the preparation)"  # type: ignore[arg-type]
         if "preparing" in (st.get("state"), st.get("phase")) else
         f"state: {st.get('state', 'unknown')} at strain {float(st.get('strain', 0.0)):.6g} of {r.strain:g}"  # type: ignore[arg-type]
         + (f", {st['collisions']} of {r.collisions} collisions" if r.collisions and "collisions" in st else ""))
        + (f"  ({st['error']})" if "error" in st else ""),
        f"asm_rs {st.get('asm_rs_version', '?')}",
        "tables:",
    ]
    if st.get("state") == "equilibrating" and st.get("stage") == "stationary":
        lines[1] = (f"state: equilibrating until stationary, at strain {float(st.get('equilibration_strain', 0.0)):.4g} "  # type: ignore[arg-type]
                    f"of the stage, window {float(st.get('window', 0.0)):.3g}, {st.get('tests', 0)} tests{_worst(st.get('last_test'))}")  # type: ignore[arg-type]
    elif isinstance(st.get("stationarity"), dict):
        t: dict[str, object] = st["stationarity"]  # type: ignore[assignment]
        verdict = "stationary after" if t.get("passed") else "not stationary at the cap,"
        lines.insert(2, f"equilibration: {verdict} {float(t.get('strain', 0.0)):.4g} strain ({t.get('tests')} tests{_worst(t.get('last_test'))})")  # type: ignore[arg-type]
    if isinstance(st.get("recorded_stationarity"), dict):
        t = st["recorded_stationarity"]  # type: ignore[assignment]
        verdict = "passes the test" if t.get("passed") else "has not passed the test"
        lines.insert(len(lines) - 2, f"recorded window: {verdict} over {float(t.get('window') or 0.0):.4g} strain "  # type: ignore[arg-type]
                     f"({t.get('tests')} tests{_worst(t.get('last_test'))})")
    rows: dict[str, int] = d["rows"]  # type: ignore[assignment]
    lines += [f"  {name:<22} {n:>10} rows" for name, n in rows.items()]
    return "\n".join(lines)


def _worst(test: object) -> str:
    """The last stationarity test's largest difference or trend, in its standard errors."""
    if not isinstance(test, dict):
        return ""
    z = [(v, k) for k, v in test.items() if k.endswith(("_difference", "_trend")) and isinstance(v, float)]
    return f"; the last's worst: {max(z)[1]} {max(z)[0]:.2f} SE" if z else ""


_quiet = False


def main(argv: Sequence[str] | None = None) -> int:
    global _quiet
    ap = argparse.ArgumentParser(prog="asm-rs", description="Affine solvent model runs: scenes in, Parquet out.")
    ap.add_argument("--version", action="version", version=f"asm-rs {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene (or resume a run)")
    r.add_argument("scene", nargs="?", help="scene TOML file")
    r.add_argument("--out", help="run folder to create")
    r.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    r.set_defaults(func=_run)
    i = sub.add_parser("info", help="summary of a run folder, or a table of a sweep folder's runs")
    i.add_argument("dir")
    i.set_defaults(func=lambda a: _info_exit(a.dir))
    w = sub.add_parser("sweep", help="run every combination of a sweep (again: resume it)")
    w.add_argument("sweep", help="sweep TOML file")
    w.add_argument("--out", required=True, help="sweep folder (new, or the same sweep's to resume)")
    w.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (default: local processes)")
    w.add_argument("--processes", type=int, help="local worker processes (default: one per core)")
    w.add_argument("-q", "--quiet", action="store_true", help="no progress, no summary")
    w.set_defaults(func=_sweep)
    rp = sub.add_parser("reproduce", help="a sweep, then the seed's figures and exponent table")
    rp.add_argument("sweep", nargs="?", help="sweep TOML file varying p (e.g. examples/sweeps/seed_3d.toml)")
    rp.add_argument("--quick", action="store_true", help="the built-in 2D sweep (N = 128) instead")
    rp.add_argument("--out", required=True, help="sweep folder (new, or the same sweep's to resume)")
    rp.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (default: local processes)")
    rp.add_argument("--processes", type=int, help="local worker processes (default: one per core)")
    rp.add_argument("--no-run", action="store_true",
                    help="analyse the finished runs of the sweep in --out as they are, without running it (beside a running sweep)")
    rp.add_argument("-q", "--quiet", action="store_true", help="no progress, no table")
    rp.set_defaults(func=_reproduce)
    t = sub.add_parser("thin", help="remove the snapshots before each run's last ones (what the analyses read)")
    t.add_argument("dir", help="run or sweep folder (also while its sweep runs)")
    t.add_argument("--snapshots", type=int, default=10, help="snapshots kept per run (default: 10, what the analyses read)")
    t.set_defaults(func=_thin)
    a = ap.parse_args(argv)
    _quiet = bool(getattr(a, "quiet", False))
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        # started in the background by a script (`asm-rs sweep ... &`) or under nohup, which
        # leave SIGINT ignored: `kill -INT` stops a run or sweep as Ctrl-C does (it saves)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = int(a.func(a))
        sys.stdout.flush()  # here, so that a closed pipe is caught below
        return code
    except AsmError as e:
        sys.stderr.write(f"asm-rs: {type(e).__name__}: {e}\n")
        return 1
    except BrokenPipeError:  # `asm-rs info DIR | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
