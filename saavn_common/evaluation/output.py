"""The ``saavn eval`` report as files: ``eval.md`` (one Markdown table), ``eval.csv`` (a row per policy and env)
and ``eval.json`` (everything, per-seed means included), each written atomically."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from saavn_common.atomic import atomic_write_text
from saavn_common.data.check import scenes_sentence
from saavn_common.env.metrics import BY_NAME, LABELS, METRICS

DIGITS = {m: BY_NAME[m].digits for m in METRICS}


def _num(v: float, digits: int) -> str:
    return f"{v:.{digits}f}" if math.isfinite(v) else "–"


def _cell(m: dict, digits: int) -> str:
    se = m["se"]
    return _num(m["mean"], digits) + (f" ± {se:.{digits}f}" if math.isfinite(se) else "")


def markdown(report: dict) -> str:
    seeds = report["seeds"]
    per = "seeds" if len(seeds) > 1 else "episodes"
    att = (f"; learned attacker from `{report['attacker_from']}` ({report['attacker_variant']})"
           if report["attacker_from"] else "")
    lines = [f"# `{report['checkpoint']}` ({report['variant']}, {report['steps']} steps){att}", "",
             f"{report['dataset']}/{report['split']}, {report['episodes']} episodes × {len(seeds)} seed"
             f"{'s' if len(seeds) > 1 else ''} ({', '.join(map(str, seeds))}) per cell; mean ± standard error over "
             f"{per}{' (of the per-seed means)' if per == 'seeds' else ''}", ""]
    if report.get("scenes"):
        lines += [scenes_sentence(report["scenes"]), ""]
    cols = ["policy", "env", *(LABELS[m] for m in METRICS)]
    lines += ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for who in ("agent", "random"):
        for e in report["envs"]:
            pol = e["policies"].get(who)
            if pol is None:
                continue
            name = report["variant"] if who == "agent" else "random (baseline)"
            lines.append("| " + " | ".join([name, e["env"], *(_cell(pol["metrics"][m], DIGITS[m]) for m in METRICS)])
                         + " |")
    lines += deltas(report)
    lines += ["", "Environments (the attacker of each; the protocol is the same for every checkpoint):", ""]
    for e in report["envs"]:
        same = f" — the same environment as {e['same_as']}" if e["same_as"] else ""
        lines.append(f"- `{e['env']}`: {e['attacker']}{same}")
    if report["skipped"]:
        lines += ["", f"Skipped (no learned attacker; pass --attacker-from): {', '.join(report['skipped'])}"]
    return "\n".join(lines) + "\n"


def deltas(report: dict) -> list[str]:
    """Markdown lines: each bracketed env against its unbracketed env when both were played (the appendix's
    Δ SPL / Δ R_mean of Table 11: perturbed minus plain, per policy); [] when there is no such pair."""
    by = {e["env"]: e for e in report["envs"]}
    rows = []
    for who in ("agent", "random"):
        for e in report["envs"]:
            plain = by.get(e["env"].split("[", 1)[0])
            if "[" not in e["env"] or plain is None or who not in e["policies"] or who not in plain["policies"]:
                continue
            d = [e["policies"][who]["metrics"][m]["mean"] - plain["policies"][who]["metrics"][m]["mean"]
                 for m in ("spl", "reward")]
            name = report["variant"] if who == "agent" else "random (baseline)"
            rows.append(f"| {name} | {e['env']} | {plain['env']} | {d[0]:+.3f} | {d[1]:+.1f} |")
    if not rows:
        return []
    return ["", "Change against the plain env (perturbed − plain, means):", "",
            "| policy | env | against | Δ SPL | Δ R_mean |", "|---|---|---|---|---|", *rows]


def csv_text(report: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    metric_cols = [f"{m}{s}" for m in (*METRICS, "length", "collisions") for s in ("", "_se", "_se_seeds",
                                                                                   "_se_episodes")]
    w.writerow(["policy", "checkpoint", "variant", "steps", "attacker_from", "split", "env", "attacker", "same_as",
                "episodes", "seeds", *metric_cols])
    for e in report["envs"]:
        for who, pol in e["policies"].items():
            vals = []
            for m in (*METRICS, "length", "collisions"):
                d = pol["metrics"][m]
                vals += [d["mean"], d["se"], d["se_seeds"], d["se_episodes"]]
            w.writerow([report["variant"] if who == "agent" else who, report["checkpoint"], report["variant"],
                        report["steps"], report["attacker_from"] or "", report["split"], e["env"], e["attacker"],
                        e["same_as"] or "", e["episodes"], len(report["seeds"]),
                        *("" if not math.isfinite(v) else f"{v:.6g}" for v in vals)])
    return buf.getvalue()


def json_text(report: dict) -> str:
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x
    return json.dumps(clean(report), indent=1, allow_nan=False) + "\n"


def write(report: dict, out: Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "eval.md", out / "eval.csv", out / "eval.json"]
    for p, text in zip(paths, (markdown(report), csv_text(report), json_text(report))):
        atomic_write_text(p, text)
    return paths
