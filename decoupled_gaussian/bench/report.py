"""The benchmark's results as the paper's Table 3 (Markdown) and matplotlib plots.

Table 3 has three blocks: scene restoration (VR-GS vs ours), object
restoration (PhysGaussian, GIC vs ours) and the object–scene interaction
(PhysGaussian, GIC, the ablations and ours). We add SSIM, the full-image
PSNR, the flow error and the rest pose, a time block, and the figures of
the GT object whose drop the interaction block compares against: the GT mesh
as Gaussians, a reference and not an upper bound (:data:`GT_OBJECT_NOTE`).
LPIPS is measured unless the run turned it off;
FID and Motion-FID only with the user's Inception weights (``--fid-weights``).
The table names each network's file or says why its columns read n/a.
"""
from __future__ import annotations

from pathlib import Path

from ..io.atomic import atomic_path
from .schema import ABLATIONS, METRICS

LABELS = {"ours": "**Ours**", "physgaussian": "PhysGaussian", "gic": "GIC", "vrgs": "VR-GS",
          "ours_no_dense": "w/o dense P_O", "ours_no_proxy": "w/o proxy P_O", "ours_no_joint": "w/o joint W",
          "ours_no_unce": "w/o UNCE", "gt_object": "GT mesh as Gaussians (reference)"}
GT_OBJECT_NOTE = ("GT mesh as Gaussians: the exact object mesh remeshed, one flattened Gaussian per triangle, its "
                  "opacity and colour fitted for gt_object.iterations steps to the masked training views and to the "
                  "novel views it is scored on; its drop is the interaction block's truth. A reference, not an upper "
                  "bound: its texture is one colour per triangle and its fit short, and a trained cloud can score "
                  "above it.")
"""Why the GT object's row is not called an upper bound (issue 21: it scored below ours, 24.48 against 27.60 dB)."""
ABLATION_ROWS = [m for m in ABLATIONS if m != "ours"]
BLOCKS = [
    ("Scene Restoration (training views vs gt_scene)", ["vrgs"] + ABLATION_ROWS + ["ours"],
     [("PSNR mask ↑", "scene_psnr_mask"), ("SSIM mask ↑", "scene_ssim_mask"), ("PSNR full ↑", "scene_psnr_full"),
      ("LPIPS ↓", "scene_lpips_mask"), ("FID ↓", "scene_fid_mask"), ("CD (×10⁻³) ↓", "scene_cd")]),
    ("Object Restoration (novel views vs gt_object)", ["physgaussian", "gic"] + ABLATION_ROWS + ["ours", "gt_object"],
     [("PSNR ↑", "object_psnr"), ("SSIM ↑", "object_ssim"), ("LPIPS ↓", "object_lpips"), ("FID ↓", "object_fid"),
      ("CD (×10⁻³) ↓", "object_cd")]),
    ("Object-Scene Interaction Simulation (drop onto our restored scene vs the GT object's drop)",
     ["physgaussian", "gic"] + ABLATION_ROWS + ["ours"],
     [("PSNR ↑", "sim_psnr"), ("SSIM ↑", "sim_ssim"), ("LPIPS ↓", "sim_lpips"), ("FID ↓", "sim_fid"),
      ("Motion-FID ↓", "sim_motion_fid"), ("flow EPE (px) ↓", "sim_flow_epe"), ("rest pos (m) ↓", "rest_pos_err"),
      ("rest rot (°) ↓", "rest_rot_err_deg")]),
    ("Time (restore step, s)", ["physgaussian", "gic", "vrgs"] + ABLATION_ROWS + ["ours"], [("seconds ↓", "seconds")]),
]


def _fmt(v, key) -> str:
    if v is None:
        return "n/a"
    if key in ("scene_ssim_mask", "object_ssim", "sim_ssim") or "lpips" in key:
        return f"{v:.3f}"
    if key == "rest_pos_err":
        return f"{v:.4f}"
    return f"{v:.2f}"


def table_rows(mean: dict, reference: dict | None) -> list[str]:
    lines = []
    for title, rows, cols in BLOCKS:
        lines += [f"**{title}**", "", "| Methods | " + " | ".join(c for c, _ in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for m in rows:
            vals = reference if m == "gt_object" else mean.get(m)
            if not vals:
                continue
            lines.append(f"| {LABELS[m]} | " + " | ".join(_fmt(vals.get(k), k) for _, k in cols) + " |")
        lines.append("")
    return lines


def _mean_reference(reference: dict) -> dict:
    keys = {k for r in reference.values() for k in r}
    out = {}
    for k in keys:
        vals = [r[k] for r in reference.values() if r.get(k) is not None]
        out[k] = sum(vals) / len(vals) if vals else None
    return out


def _lpips_note(lpips: dict | None) -> str:
    if lpips is None:
        return "LPIPS: n/a, turned off for this run (--no-lpips)."
    return f"LPIPS: the network in {lpips['weights']} (SHA-256 {lpips['sha256'][:12]}…)."


def _fid_note(fid: dict | None) -> str:
    if fid is None:
        return ("FID, Motion-FID: n/a, no Inception weights given (--fid-weights PATH: pytorch-fid's "
                "pt_inception-2015-12-05 state dict; none is downloaded).")
    return (f"FID, Motion-FID: Inception pool3 features, weights {fid['weights']} (SHA-256 {fid['sha256'][:12]}…); "
            "Motion-FID on DIS optical flow coloured by direction and length.")


def markdown(results: dict) -> str:
    n = len(results["cases"])
    lines = [f"# Decoupling benchmark: {results.get('suite', '')}", "",
             f"Mean over {n} case(s): {', '.join(results['cases'])}. Wall time {results.get('wall_s', 0):.0f} s.",
             "", _lpips_note(results.get("lpips")), "", _fid_note(results.get("fid")), "", GT_OBJECT_NOTE, ""]
    lines += table_rows(results["mean"], _mean_reference(results.get("reference", {})))
    for name, err in results.get("errors", {}).items():
        lines.append(f"- case {name} failed: {err}")
    for name, per in results["cases"].items():
        lines += [f"<details><summary>case {name}</summary>", ""]
        lines += table_rows(per, results.get("reference", {}).get(name))
        lines += ["</details>", ""]
    return "\n".join(lines) + "\n"


def plot(results: dict, path: Path) -> Path:
    """One bar chart per metric (mean over the cases), methods side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mean = results["mean"]
    keys = [k for k in METRICS if any(v.get(k) is not None for v in mean.values())]
    cols = 4
    rows = max(1, -(-len(keys) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, k in zip(axes.flat, keys):
        ms = [m for m in mean if mean[m].get(k) is not None]
        ax.bar(range(len(ms)), [mean[m][k] for m in ms], color=["tab:red" if m == "ours" else "tab:gray" for m in ms])
        ax.set_xticks(range(len(ms)), [LABELS[m].strip("*") for m in ms], rotation=45, ha="right", fontsize=7)
        ax.set_title(k, fontsize=9)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def write_report(results: dict, out: Path) -> dict:
    """``OUT/table.md`` and ``OUT/metrics.png``."""
    out = Path(out)
    with atomic_path(out / "table.md") as tmp:
        Path(tmp).write_text(markdown(results))
    return {"table": out / "table.md", "plot": plot(results, out / "metrics.png")}
