"""The evaluation's report: markdown tables of every section (``report.md``, its glossary the
:mod:`dcmm.evaluate` docstring), the raw figures (``metrics.json``) and PNG plots."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from dcmm.io.files import atomic_path, atomic_write_text, json_safe


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


# ---- markdown ----------------------------------------------------------------------------------


def format_rows(rows: list[dict]) -> str:
    head = ("| set | FD | nn_train | nn_other | diversity | coverage | std_ratio | accel | joint speed cm/s | "
            "jerk cm/s^3 | foot sliding | after clean-up |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['set']} | {_fmt(r.get('fd'), '.2f')} | {_fmt(r['nn_train'], '.3f')} | {r['nn_other']:.3f} | "
            f"{r.get('diversity', float('nan')):.2f} | {r['coverage']:.3f} | {r['std_ratio']:.3f} | "
            f"{r['acceleration']:.4f} | {_fmt(r.get('joint_speed'), '.1f')} | {_fmt(r.get('joint_jerk'), '.0f')} | "
            f"{_fmt(r['foot_sliding'], '.3f')} | {_fmt(r['foot_sliding_clean'], '.3f')} |" for r in rows]
    return "\n".join([head] + body)


def format_birthday(b: dict) -> str:
    sizes = b["sizes"]
    lines = [f"Near-duplicate threshold {b['threshold']:.3f} (median distance of a real window to the same "
             "motion one source frame later).\n", "| set | " + " | ".join(f"s={s}" for s in sizes) + " | support estimate |",
             "|---|" + "---|" * (len(sizes) + 1)]
    for name, r in b["sets"].items():
        rates = [_fmt(r["rates"].get(str(s)), ".2f") for s in sizes]
        est = f"~{r['support']:,}" if r["exact"] else f"> {r['support']:,}"
        lines.append(f"| {name} | " + " | ".join(rates) + f" | {est} (pool {r['pool']}) |")
    return "\n".join(lines)


def format_keypose(k: dict) -> str:
    lines = ["| method | keys | n | ok@tol | <=1 deg | <=2 deg | s median | s p90 | iters median | error | "
             "key err deg | realism (nn train) |", "|" + "---|" * 12]
    for s in k["summary"]:
        lines.append(f"| {s['method']} | {s['n_keys']} | {s['n']} | {s['success_tol']:.0%} | {s['success_1deg']:.0%} | "
                     f"{s['success_2deg']:.0%} | {s['seconds_median']:.2f} | {s['seconds_p90']:.2f} | "
                     f"{s['iterations_median']:.0f} | {s['error_mean']:.3f} | {s['key_error_deg_mean']:.2f} | "
                     f"{s['realism_mean']:.2f} |")
    lines.append(f"\nRealism of the query windows themselves: {k['query_realism']:.2f}; CMA-ES cap {k['max_iter']} "
                 f"iterations, tolerance {k['tol']}.")
    return "\n".join(lines)


def format_inbetween(ib: dict) -> str:
    gaps = list(ib["gaps"])
    methods = list(next(iter(ib["gaps"].values()))["scores"])
    lines = []
    for metric, title in (("l2q", "L2Q"), ("l2p", "L2P"), ("npss", "NPSS"), ("l2q_keys", "L2Q at the key frames")):
        lines += [f"\n{title} (lower is better)\n", "| method | " + " | ".join(f"gap {g}" for g in gaps) + " |",
                  "|---|" + "---|" * len(gaps)]
        for mth in methods:
            vals = [ib["gaps"][g]["scores"][mth][metric] for g in gaps]
            lines.append(f"| {mth} | " + " | ".join(f"{v:.4f}" if metric == "npss" else f"{v:.3f}" for v in vals) + " |")
    warped = [m for m in methods if m.endswith("+ warp")]
    for mth in warped:
        sizes = " / ".join(f"{ib['gaps'][g]['scores'][mth]['warp_max_deg_mean']:.1f}" for g in gaps)
        jerk = " / ".join(f"{ib['gaps'][g]['scores'][mth]['warp_jerk_added_pct']:+.1f}" for g in gaps)
        lines.append(f"\n{mth}: largest offset per window {sizes} deg (mean), jerk added {jerk} % (gaps {' / '.join(gaps)}).")
    return "\n".join(lines)


def format_transition(tr: dict) -> str:
    lines = ["| clip | foot sliding | peak joint accel cm/s^2 | jerk cm/s^3 | feature accel | realism (nn test) |",
             "|---|---|---|---|---|---|"]
    for name, r in tr["rows"].items():
        lines.append(f"| {name} | {r['foot_sliding']:.3f} | {r['peak_acceleration']:.0f} | {r['joint_jerk']:.0f} | "
                     f"{r['acceleration']:.4f} | {_fmt(r.get('realism'), '.2f')} |")
    return "\n".join(lines)


def format_report(res: dict) -> str:
    enc = res.get("encoder")
    enc_text = ("no encoder: Frechet distance not computed" if not enc else
                f"motion encoder trained {enc['steps']} steps on real train windows; held-out accuracy "
                f"content {enc['test_accuracy']['content']:.0%}, style {enc['test_accuracy']['style']:.0%}")
    glossary = sys.modules[__package__].__doc__.split("\n\n", 1)[1]  # the package docstring after its title
    parts = [f"# DCMM evaluation\n\nModel: {res['model']['kind']}, {res['model'].get('steps', '?')} training steps; "
             f"{res['config']['n']} clips per set; {res['seconds']['total']:.0f} s.\nFrechet features: {enc_text}.\n",
             "## Sample quality\n", format_rows(res["rows"]),
             "\n## Support (birthday paradox test)\n", format_birthday(res["birthday"]),
             "\n## Key-pose search\n", format_keypose(res["keypose"]),
             f"\n## In-betweening (LAFAN1 scores, {len(res['inbetween']['windows'])} test windows per gap)\n",
             format_inbetween(res["inbetween"])]
    if res.get("transition"):
        parts += [f"\n## Transitions ({res['transition']['pairs']} latent pairs)\n", format_transition(res["transition"])]
    parts += ["\n## What the figures mean\n", glossary,
              "\n![quality](quality.png)\n![support](support.png)\n![in-betweening](inbetween.png)\n"]
    return "\n".join(parts)


# ---- plots -------------------------------------------------------------------------------------


def _plot_quality(plt, rows: list[dict]):
    keys = [k for k in ("fd", "nn_train", "diversity", "coverage", "std_ratio", "foot_sliding") if k in rows[0]]
    fig, axes = plt.subplots(1, len(keys), figsize=(3 * len(keys), 3.4))
    for ax, k in zip(np.atleast_1d(axes), keys):
        ax.bar(range(len(rows)), [np.nan_to_num(r[k]) for r in rows], color=[f"C{i}" for i in range(len(rows))])
        ax.set_title(k + (" (log scale)" if k == "fd" else ""))
        if k == "fd":
            ax.set_yscale("log")
        ax.set_xticks(range(len(rows)), [r["set"][:14] for r in rows], rotation=45, ha="right", fontsize=7)
    return fig


def _plot_support(plt, b: dict):
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for name, r in b["sets"].items():
        s = [int(k) for k in r["rates"]]
        ax.plot(s, list(r["rates"].values()), marker="o", label=name)
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xticks(b["sizes"], [str(s) for s in b["sizes"]])
    ax.minorticks_off()
    ax.set_xlabel("batch size s")
    ax.set_ylabel("P(near-duplicate in batch)")
    ax.legend(fontsize=7)
    return fig


def _plot_inbetween(plt, ib: dict):
    gaps = [int(g) for g in ib["gaps"]]
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    for ax, metric in zip(axes, ("l2q", "l2p", "npss")):
        for mth in next(iter(ib["gaps"].values()))["scores"]:
            ax.plot(gaps, [ib["gaps"][str(g)]["scores"][mth][metric] for g in gaps], marker="o", label=mth)
        ax.set_title(metric.upper())
        ax.set_xlabel("gap (frames)")
    axes[0].legend(fontsize=7)
    return fig


def _plots(res: dict, out: Path) -> None:
    import matplotlib  # here: it takes seconds to import, and only the report draws

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, draw, part in (("quality.png", _plot_quality, res["rows"]), ("support.png", _plot_support, res["birthday"]),
                             ("inbetween.png", _plot_inbetween, res["inbetween"])):
        fig = draw(plt, part)
        fig.tight_layout()
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
        plt.close(fig)


def write_report(res: dict, out: str) -> str:
    """report.md, metrics.json and PNG plots into ``out``; returns the report text."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "metrics.json", json.dumps(json_safe(res), indent=1, default=float, allow_nan=False))
    _plots(res, out_dir)
    text = format_report(res)
    atomic_write_text(out_dir / "report.md", text)
    return text
