"""Summaries of a 3DGS PLY or a dataset, for ``dgs info`` and for scripts (``--json``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .gaussians import GaussianCloud
from .io.dataset import Dataset


def _stats(x: np.ndarray) -> dict:
    return {"min": float(x.min()), "mean": float(x.mean()), "median": float(np.median(x)), "max": float(x.max())}


def summarize_cloud(cloud: GaussianCloud, path: Path | None = None) -> dict:
    means = cloud.means.detach().cpu().numpy()
    return {
        "kind": "gaussians",
        "path": None if path is None else str(path),
        "count": len(cloud),
        "sh_degree": cloud.sh_degree,
        "bbox_min": means.min(0).tolist(),
        "bbox_max": means.max(0).tolist(),
        "opacity": _stats(cloud.opacities.detach().cpu().numpy()),
        "scale": _stats(cloud.scales.detach().cpu().numpy().max(-1)),
        "extra_fields": {k: list(v.shape[1:]) for k, v in cloud.extras.items()},
    }


def summarize_dataset(ds: Dataset, downscale: int = 1) -> dict:
    cams = ds.cameras
    sizes = sorted({(c.width, c.height) for c in cams})
    first = cams[0]
    return {
        "kind": "dataset",
        "path": str(ds.root),
        "downscale": downscale,
        "camera_count": len(cams),
        "resolutions": [list(s) for s in sizes],
        "intrinsics": {"fx": first.fx, "fy": first.fy, "cx": first.cx, "cy": first.cy,
                       "width": first.width, "height": first.height,
                       "shared": len({(c.fx, c.fy, c.cx, c.cy) for c in cams}) == 1},
        "distorted": any(c.distortion is not None for c in cams),
        "has_masks": ds.has_masks,
        "points": 0 if ds.points is None else int(len(ds.points)),
        "cameras": [c.to_json() for c in cams],
    }


def format_summary(s: dict) -> str:
    """Human-readable lines (the JSON keys, without the per-camera list)."""
    if s["kind"] == "gaussians":
        lines = [
            f"3DGS PLY {s['path']}",
            f"  Gaussians: {s['count']}   SH degree: {s['sh_degree']}",
            f"  bbox: min {np.round(s['bbox_min'], 4).tolist()}  max {np.round(s['bbox_max'], 4).tolist()}",
            "  opacity: min {min:.3f} median {median:.3f} max {max:.3f}".format(**s["opacity"]),
            "  largest scale: min {min:.4g} median {median:.4g} max {max:.4g}".format(**s["scale"]),
            f"  extra fields: {', '.join(f'{k}{v}' for k, v in s['extra_fields'].items()) or 'none'}",
        ]
    else:
        i = s["intrinsics"]
        lines = [
            f"dataset {s['path']} (downscale {s['downscale']})",
            f"  cameras: {s['camera_count']}   resolution(s): {', '.join(f'{w}x{h}' for w, h in s['resolutions'])}",
            f"  intrinsics{' (shared)' if i['shared'] else ' (first camera)'}: "
            f"fx={i['fx']:.2f} fy={i['fy']:.2f} cx={i['cx']:.2f} cy={i['cy']:.2f}",
            f"  distortion: {'yes (undistorted on load)' if s['distorted'] else 'no'}   "
            f"masks: {'yes' if s['has_masks'] else 'no'}   initial points: {s['points']}",
        ]
    return "\n".join(lines)
