"""The figure and the Markdown rows of a watched run (bench/watched_run.py): learning, progress through the
incident, disk growth.

    .venv/bin/python bench/watched_report.py --run runs/watched --report docs/results/watched
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from saavn_common.plots import save_figure  # noqa: E402
from saavn_common.rl.curve import read_curve  # noqa: E402


def jsonl(path: Path) -> list[dict]:
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()] if path.exists() else []


def smooth(xs: list[float], k: int = 25) -> list[float]:
    out, acc = [], []
    for x in xs:
        acc.append(x)
        acc = acc[-k:]
        out.append(sum(acc) / len(acc))
    return out


def draw(run: Path, report: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    summary = json.loads((report / "summary.json").read_text())
    samples = jsonl(report / "samples.jsonl")
    curve = read_curve(run)
    evals = [r for r in jsonl(run / "eval" / "results.jsonl") if r["env"] == "clean" and r["policy_version"] >= 0]
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4.2))
    steps = [r["step"] for r in curve]
    a1.plot(steps, smooth([r["success"] for r in curve]), color="C0", label="training SR (last 50 episodes)")
    a1.plot(steps, smooth([r["spl"] for r in curve]), color="C1", label="training SPL")
    if evals:
        a1.plot([r["steps"] for r in evals], [r["metrics"]["spl"] for r in evals], "o-", color="C2", ms=3,
                label=f"val SPL, clean ({evals[0]['episodes']} episodes)")
    a1.set(xlabel="environment steps", ylabel="SR / SPL (0-1)", ylim=(0, 1), title="learning (mp3d-like, SAAVN:PVC)")
    a1.xaxis.set_major_formatter(EngFormatter())
    r1 = a1.twinx()   # the mean return moves long before SR does on houses this large
    r1.plot(steps, smooth([r["r_mean"] for r in curve]), color="C7", lw=1, label="training R_mean (right axis)")
    r1.set_ylabel("R_mean")
    lines = a1.get_legend_handles_labels(), r1.get_legend_handles_labels()
    a1.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], loc="upper left", fontsize=8)

    inc = summary["incident"]
    t_stop = inc["at_s"] / 60
    mins = [s["t"] / 60 for s in samples if s["version"] is not None]
    a2.plot(mins, [s["version"] for s in samples if s["version"] is not None], ".-", color="C0", ms=3)
    a2.axvspan(t_stop, t_stop + inc["sigkill_s"] / 60, color="C3", alpha=0.25, label="learner hung (SIGSTOP)")
    a2.axvline(t_stop + inc["alert_active_at_am_s"] / 60, color="C3", ls="--", lw=1,
               label=f"SaavnLearnerDown firing (+{inc['alert_active_at_am_s']:.0f} s)")
    a2.axvline(t_stop + inc["webhook_resolved_s"] / 60, color="C2", ls="--", lw=1,
               label=f"resolved at the webhook (+{inc['webhook_resolved_s']:.0f} s)")
    a2.set(xlabel="minutes", ylabel="weights version", title="progress through the incident")
    a2.legend(loc="upper left", fontsize=8)

    disk = [s for s in samples if s["rir_bytes"] > 0]
    a3.plot([s["t"] / 60 for s in disk], [s["rir_bytes"] / 1e9 for s in disk], color="C4",
            label="RIRs synthesised (GB, left)")
    a3.set(xlabel="minutes", ylabel="RIRs on disk (GB)", title="disk growth")
    r3 = a3.twinx()
    r3.plot([s["t"] / 60 for s in samples], [s["run_dir_bytes"] / 1e6 for s in samples], color="C5",
            label="run directory (MB, right)")
    r3.set_ylabel("run directory (MB)")
    lines = a3.get_legend_handles_labels(), r3.get_legend_handles_labels()
    a3.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], loc="upper left", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, report / "watched_run.png", dpi=150)


def markdown(report: Path) -> str:
    """The run's numbers as Markdown rows (docs/results.md), straight from summary.json and samples.jsonl."""
    s = json.loads((report / "summary.json").read_text())
    samples = jsonl(report / "samples.jsonl")
    inc, tr, dash = s["incident"], s["training"], s["dashboard"]
    empty = [d["panel"] for d in dash if d["series"] == 0]
    low = min(dash, key=lambda d: d["coverage"])
    full = sum(d["coverage"] >= 0.95 for d in dash)
    rss = [x["rss_bytes"] for x in samples if x.get("rss_bytes")]
    g = s["disk_growth_bytes_per_hour"]
    rows = [
        ("run", f"{s['duration_s'] / 60:.0f} min of `saavn up` at {s['commit']}: {tr['last_step']:,} env steps, "
                f"{tr['last_version']} versions, {tr['evaluations']} evaluated versions (baseline included)"),
        ("incident", f"learner SIGSTOP at {inc['at_s'] / 60:.1f} min (v{inc['version_before']:.0f}); "
                     f"`SaavnLearnerDown` active at the Alertmanager after {inc['alert_active_at_am_s']:.0f} s, at "
                     f"the webhook after {inc['webhook_firing_s']:.0f} s (receiver `{inc['firing_receiver']}`); "
                     f"SIGKILL at {inc['sigkill_s']:.0f} s; restarted by `saavn up` with --resume "
                     f"({'; '.join(tr['resumed'])}); the resolved notification {inc['webhook_resolved_s']:.0f} s "
                     f"after the stop"),
        ("alerts that fired", ", ".join(f"`{a}`" for a in s["alerts_fired"]) or "none"),
        ("dashboard", f"{len(dash)} panel queries ({s['args']['run_id']} in the run variable), {len(dash) - len(empty)} "
                      f"with data; {full} with a value at >= 95 % of the 30 s steps; the lowest: {low['panel']} at "
                      f"{low['coverage']:.0%} (longest gap {low['longest_gap_s']:.0f} s)"),
        ("disk per hour", f"RIRs synthesised {g['rir_bytes'] / 1e9:.1f} GB/h (lazy tree), run directory "
                          f"{g['run_dir_bytes'] / 1e6:.1f} MB/h"),
        ("memory", f"RSS of all saavn processes {min(rss) / 1e9:.1f}-{max(rss) / 1e9:.1f} GB" if rss else "n/a"),
    ]
    return "| what | measured |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="the run directory")
    ap.add_argument("--report", required=True, help="the watched run's report directory (summary.json)")
    ap.add_argument("--markdown", action="store_true", help="also print the numbers as Markdown rows")
    a = ap.parse_args(argv)
    print(draw(Path(a.run), Path(a.report)))
    if a.markdown:
        print(markdown(Path(a.report)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
