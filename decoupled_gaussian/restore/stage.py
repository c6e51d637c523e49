"""``decouple`` on a segmented workspace: read the segment outputs, restore, write ``restore/``.

Reads the workspace's :class:`~decoupled_gaussian.workspace.SegmentFiles`:
object, scene and the projected masks M_O^proj. The object masks M_O^GT come
from ``masks_dir`` when given (label maps, e.g. the benchmark's ``masks/`` or
SAM2's), else segment's click masks when segment made them from clicks, else
the dataset's own per-view masks. In a label map the object is the label that
overlaps M_O^proj most over all views.

Writes the workspace's :class:`~decoupled_gaussian.workspace.RestoreFiles`
(G_O with its ``interior`` field, the dense interior points unless
--no-dense, the restored scene, the patch, proxy points and the Poisson
meshes) and a ``decouple`` entry in ``report.json`` with config, timings per
step and counts.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import log
from ..cameras import Camera
from ..errors import UserError
from ..io.atomic import StagedFolder, atomic_path
from ..io.images import load_images, load_mask
from ..io.masks import MaskFolder
from ..io.mesh import write_mesh_ply
from ..io.ply import read_ply, write_ply, write_points_ply
from ..workspace import RestoreFiles, Workspace
from .config import DecoupleConfig
from .decouple import DecoupleResult, decouple
from .inpaint import make_inpainter


@dataclass
class DecoupleStageResult:
    out_dir: Path
    result: DecoupleResult
    mask_source: str


def object_label(label_maps: list[np.ndarray | None], projected: list[np.ndarray]) -> int:
    """The non-zero label with the largest IoU against M_O^proj, pooled over the views."""
    inter: dict[int, int] = {}
    union: dict[int, int] = {}
    for lab, proj in zip(label_maps, projected):
        if lab is None:
            continue
        for v in np.unique(lab[lab > 0]):
            m = lab == v
            inter[int(v)] = inter.get(int(v), 0) + int((m & proj).sum())
            union[int(v)] = union.get(int(v), 0) + int((m | proj).sum())
    if not inter:
        raise UserError("the object mask files hold no non-zero label in any view")
    return max(inter, key=lambda v: inter[v] / max(union[v], 1))


def gt_object_masks(ws: Workspace, cameras: list[Camera], projected: list[np.ndarray],
                    masks_dir: Path | None) -> tuple[list[np.ndarray], str, bool]:
    """M_O^GT per view (empty where a view has no mask: those views are skipped), where they came from, and
    whether they are our own click-GrabCut estimate (segment/click_masks) rather than masks given to us."""
    estimated = False
    if masks_dir is not None:
        if not Path(masks_dir).is_dir():
            raise UserError(f"--masks {masks_dir}: not a folder")
        maps, source = MaskFolder(Path(masks_dir)).read(cameras), str(masks_dir)
    elif ws.segment.click_masks.is_dir():
        folder = ws.segment.click_masks
        maps, source = MaskFolder(folder).read(cameras), str(folder)
        estimated = True
    elif any(c.mask_path is not None for c in cameras):
        maps = [load_mask(c) if c.mask_path is not None else None for c in cameras]
        source = "dataset masks"
    else:
        raise UserError("no object masks M_O^GT: pass --masks DIR (label maps per view, <image stem>.png)")
    if all(m is None for m in maps):
        raise UserError(f"{source}: no mask file for any training view")
    label = object_label(maps, projected)
    return ([np.zeros((c.height, c.width), bool) if m is None else m == label for m, c in zip(maps, cameras)], source,
            estimated)


def write_outputs(out: RestoreFiles, result: DecoupleResult, dense: bool) -> None:
    """Every file of :class:`RestoreFiles`; without ``dense`` no interior points, which is how dgs simulate knows."""
    write_ply(out.object_ply, result.object)
    if dense:
        with atomic_path(out.interior) as tmp:
            np.save(tmp, result.interior.astype(np.float32))
    write_ply(out.scene_ply, result.scene)
    write_ply(out.patch_ply, result.patch)
    write_points_ply(out.proxy_points_ply, result.proxy.points, (result.proxy.colors * 255).round().astype(np.uint8))
    for path, (v, f) in ((out.scene_poisson_ply, result.meshes.scene_poisson),
                         (out.object_poisson_ply, result.meshes.object_poisson),
                         (out.scene_patch_ply, result.meshes.patch)):
        write_mesh_ply(path, v, f, "f8")


def decouple_workspace(workspace: str | Path, config: DecoupleConfig, masks_dir: Path | None = None,
                       device: str = "cpu", test_every: int = 8) -> DecoupleStageResult:
    """Run :func:`decouple` on a segmented workspace's training views and write ``restore/``."""
    config.validate()
    inpainter = make_inpainter(config.inpainter, config.lama_checkpoint, config.inpaint_radius, device)  # fail early
    t0 = time.time()
    ws = Workspace(workspace, writable=True)
    seg = ws.segment
    for path in (seg.object_ply, seg.scene_ply):
        if not path.exists():
            raise UserError(f"{path}: not found; run dgs segment on this workspace first")
    cameras = ws.cameras("train", test_every)
    obj = read_ply(seg.object_ply).to(device)
    scene = read_ply(seg.scene_ply).to(device)
    for c in (obj, scene):
        c.extras.pop("affinity", None)
    images = load_images(cameras)
    proj_maps = MaskFolder(seg.masks).read(cameras)
    if any(m is None for m in proj_maps):
        raise UserError(f"{seg.masks}: projected masks missing for some views; "
                        "rerun dgs segment")
    projected = [m > 0 for m in proj_maps]
    masks, source, estimated = gt_object_masks(ws, cameras, projected, masks_dir)
    support = ws.segment.support() if seg.support_json.exists() else None
    load_s = time.time() - t0

    result = decouple(obj, scene, cameras, images, masks, config, inpainter=inpainter, background=ws.background(),
                      masks_estimated=estimated, support=None if support is None else (support.normal, support.offset))

    t = time.time()
    staged = StagedFolder(ws.restore.dir)  # every output appears together, and only this run's
    write_outputs(RestoreFiles(staged.path), result, config.dense)
    out = ws.restore
    timings = {"load_s": load_s, **result.timings, "write_s": time.time() - t, "total_s": time.time() - t0}
    metrics = {**result.metrics, "mask_source": source, "training_views": len(cameras),
               "outputs": {p.name: str(p) for p in (out.object_ply, out.interior, out.scene_ply, out.patch_ply,
                                                    out.proxy_points_ply, out.scene_poisson_ply,
                                                    out.object_poisson_ply, out.scene_patch_ply)}}
    ws.publish_stage(staged, "decouple", {**config.to_json(), "test_every": test_every, "device": device}, timings,
                     metrics)
    log.info(f"decouple: object {len(result.object)} Gaussians ({len(result.interior)} interior), "
             f"scene patch {len(result.patch)} Gaussians -> {out.dir} in {timings['total_s']:.1f} s")
    return DecoupleStageResult(out.dir, result, source)
