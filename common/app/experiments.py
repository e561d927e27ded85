"""``sightline experiments``: the paper's four scenarios (Section V) and the two object-permanence ones
(``four-static``: an occluder hidden behind a nearer one; ``leave-reenter``: an occluder leaves the view
and comes back) x the four controllers.

Each run is a full ``sightline run`` (separate processes over Zenoh). Outputs in ``-o DIR``:

* ``<scenario>_<controller>.json``: the run summaries;
* ``fig6_<scenario>.png``: Fig. 6-style distance d(T, O_j) over time, one panel per occluder, one line per
  controller, the d_min line dashed;
* ``outcomes.md``: min distance per occluder, violation time, final feature error, target detected fraction;
* ``timing.md``: Table I-style MPC and CBF-QP solve times (mean, min, max, std) [ms];
* ``results.md``: both tables, with the paper's figures for reference.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common.app.launch import TRANSPORTS, RunOptions, run_loop
from common.modes import Clock, Controller, Perception
from common.rig import RIG_PRESETS

SCENARIOS = ("one-static", "two-static", "three-static", "dynamic", "four-static", "leave-reenter")
PAPER_NOTE = (
    "Paper (Fig. 6, hardware): MPC alone reaches 12.87 px (one-static), 7.43 / 11.25 px (two-static) and 0 px "
    "(three-static, object 3) against d_min = 20 px; the hierarchical controller stays at or above ~20 px "
    "(single-pixel deviations). Table I: MPC 23.7-42.5 ms mean, CBF-QP 0.12-0.33 ms mean."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--perception", choices=Perception.values(), default=Perception.SYNTHETIC.value)
    parser.add_argument("--clock", choices=Clock.values(), default=Clock.LOCKSTEP.value)
    parser.add_argument("-o", "--output", default="runs/experiments", metavar="DIR", help="output directory")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), metavar="NAME")
    parser.add_argument(
        "--controllers",
        nargs="+",
        default=None,
        choices=Controller.values(),
        help="default: all four; with --seeds: hierarchical and mpc",
    )
    parser.add_argument(
        "--reuse", action="store_true", help="keep summaries already in DIR instead of re-running"
    )
    parser.add_argument(
        "--seeds",
        type=int,
        metavar="N",
        help="Monte Carlo: every scenario x controller over run seeds 0..N-1",
    )
    parser.add_argument("--jobs", type=int, default=1, metavar="J", help="Monte Carlo: runs in parallel")
    parser.add_argument("--seed-base", type=int, default=0, metavar="S", help="Monte Carlo: first seed")
    parser.add_argument("--rig", choices=RIG_PRESETS, help="replace every scenario's [rig] by a preset")
    parser.add_argument(
        "--transport",
        choices=TRANSPORTS,
        default=None,
        help="inproc (default with --seeds: one process per run, no Zenoh) or zenoh (separate services)",
    )


def run_matrix(
    scenarios,
    controllers,
    out: Path,
    perception: str,
    clock: str,
    reuse: bool = False,
    rig=None,
    transport="zenoh",
) -> dict:
    """Run every (scenario, controller); returns {(scenario, controller): summary}."""
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for sc in scenarios:
        for ctl in controllers:
            path = out / f"{sc}_{ctl}.json"
            if reuse and path.exists():
                results[(sc, ctl)] = json.loads(path.read_text())
                continue
            opts = RunOptions(
                scenario=sc,
                controller=ctl,
                perception=perception,
                clock=clock,
                summary=str(path),
                log_dir=str(out / "logs" / f"{sc}_{ctl}"),
                rig=rig,
                transport=transport,
            )
            results[(sc, ctl)] = run_loop(opts)
            s = results[(sc, ctl)]
            print(
                f"{sc:>13} {ctl:>12}: ended by {s['ended_by']}, min d {_mins(s)}, "
                f"violation {s['violation_s']:.2f} s, final error {_f(s['final_feature_error_px'])} px",
                flush=True,
            )
    return results


def _f(v, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _mins(s: dict) -> str:
    return ", ".join(f"O{k}: {_f(v, 1)}" for k, v in s["min_distance_px"].items())


def outcomes_table(results: dict) -> str:
    lines = [
        "| scenario | controller | min distance [px] (d_min) | violation [s] | final error [px] | target detected |",
        "|---|---|---|---|---|---|",
    ]
    for (sc, ctl), s in results.items():
        lines.append(
            f"| {sc} | {ctl} | {_mins(s)} ({s['d_min_px']:.0f}) | {s['violation_s']:.2f} | "
            f"{_f(s['final_feature_error_px'])} | {100 * s['target_detected_fraction']:.1f} % |"
        )
    return "\n".join(lines) + "\n"


def timing_table(results: dict) -> str:
    lines = [
        "| scenario | controller | solver | mean [ms] | min [ms] | max [ms] | std [ms] | n |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (sc, ctl), s in results.items():
        for solver, label in (("mpc", "MPC"), ("cbf", "CBF-QP")):
            t = s["timing_ms"][solver]
            if not t["n"]:
                continue
            lines.append(
                f"| {sc} | {ctl} | {label} | {_f(t['mean'], 3)} | {_f(t['min'], 3)} | {_f(t['max'], 3)} | "
                f"{_f(t['std'], 3)} | {t['n']} |"
            )
    return "\n".join(lines) + "\n"


def figure(scenario: str, runs: dict[str, dict], path: Path) -> None:
    """Fig. 6 style: d(T, O_j) over time per occluder, one line per controller, d_min dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    any_run = next(iter(runs.values()))
    occ = list(any_run["min_distance_px"])
    fig, axes = plt.subplots(
        1, max(1, len(occ)), figsize=(4.2 * max(1, len(occ)), 3.2), squeeze=False, sharey=True
    )
    for ax, k in zip(axes[0], occ, strict=False):
        for ctl, s in runs.items():
            t = s["series"]["t"]
            d = [float("nan") if x is None else x for x in s["series"]["distance_px"].get(k, [])]
            ax.plot(t[: len(d)], d, label=ctl, lw=1.3)
        ax.axhline(any_run["d_min_px"], color="k", ls="--", lw=1, label="d_min")
        ax.set_title(f"{scenario}: Obj{k}")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    top = max((ax.get_ylim()[1] for ax in axes[0]), default=1.0)
    for ax in axes[0]:  # the paper's scale: far-away excursions are cut off, the d_min region stays readable
        ax.set_ylim(0.0, min(top, 15.0 * any_run["d_min_px"]))
    axes[0][0].set_ylabel("d(T, O_j) [px]")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_reports(results: dict, out: Path) -> dict[str, Path]:
    paths = {}
    for sc in dict.fromkeys(k[0] for k in results):
        runs = {ctl: s for (s_name, ctl), s in results.items() if s_name == sc}
        paths[f"fig6_{sc}"] = out / f"fig6_{sc}.png"
        figure(sc, runs, paths[f"fig6_{sc}"])
    outcomes, timing = outcomes_table(results), timing_table(results)
    (out / "outcomes.md").write_text(outcomes)
    (out / "timing.md").write_text(timing)
    (out / "results.md").write_text(
        f"# Sightline experiments\n\n## Outcomes\n\n{outcomes}\n## Solve times (Table I style)\n\n{timing}\n{PAPER_NOTE}\n"
    )
    paths.update(outcomes=out / "outcomes.md", timing=out / "timing.md", results=out / "results.md")
    return paths


def run(args: argparse.Namespace) -> int:
    import sys

    out = Path(args.output)
    if args.seeds:
        from common.app.montecarlo import MC_CONTROLLERS, run_montecarlo
        from common.app.montecarlo import write_reports as write_mc

        if args.clock != "lockstep":
            raise SystemExit("sightline experiments --seeds: Monte Carlo runs the lockstep clock")
        mc = run_montecarlo(
            args.scenarios,
            args.controllers or list(MC_CONTROLLERS),
            args.seeds,
            args.jobs,
            out,
            args.perception,
            args.rig,
            args.transport or "inproc",
            args.reuse,
            args.seed_base,
        )
        command = (
            "sightline " + " ".join(sys.argv[1:])
            if sys.argv[1:2] == ["experiments"]
            else "sightline experiments"
        )
        paths = write_mc(mc, out, command)
        print(paths["table"].read_text())
        print("wrote: " + ", ".join(str(p) for p in paths.values()))
        return 0
    results = run_matrix(
        args.scenarios,
        args.controllers or list(Controller.values()),
        out,
        args.perception,
        args.clock,
        args.reuse,
        args.rig,
        args.transport or "zenoh",
    )
    paths = write_reports(results, out)
    print((out / "outcomes.md").read_text())
    print((out / "timing.md").read_text())
    print("wrote: " + ", ".join(str(p) for p in paths.values()))
    return 0
