"""Where the multi-view 2D label maps come from, behind one small protocol.

The paper trains its affinity features on SAM2 labels (§4.1.2). SAM2 needs
weights a user must bring, so the default for a real capture is SAM-free:

* :class:`MaskDir`: label-map PNGs per view (the benchmark scenes ship them);
* :class:`ClickGrabCut`: GrabCut in the clicked view, seeded by the click and
  the rendered depth/normal discontinuities, lifted to the Gaussians by
  visibility voting, rendered into every view and refined there by GrabCut
  seeded with the rendered mask; two rounds. A :class:`PlanePrior` (the
  dominant plane the object sticks out of, by RANSAC on the clicked view's
  surface) overrules colour where geometry is clear: on-plane pixels and
  Gaussians are background, well-off-plane pixels reached from the object are
  object (``SegmentConfig.plane_prior`` turns it off);
* :class:`Sam2Video`: SAM2's video predictor prompted by the clicks (optional).

Every source returns one ``[H, W]`` int64 map per camera: 0 background,
1..C-1 objects, ``IGNORE`` (-1) for pixels that supervise nothing.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import torch

from .. import log
from ..cameras import Camera, camera_up, scene_extent
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import write_json
from ..io.masks import MaskFolder, write_masks
from ..render.helpers import render_planar
from ..support import ransac_plane
from .config import SegmentConfig
from .features import IGNORE
from .select import Click


@dataclass
class SegmentInputs:
    """What a label source may look at: the prepared Gaussians, the cameras and their images."""

    cloud: GaussianCloud
    cameras: list[Camera]
    images: list[torch.Tensor]  # [H, W, 3] float in [0, 1]
    config: SegmentConfig


class LabelSource(Protocol):
    """Anything that turns a scene into per-view label maps."""

    name: str

    def label_maps(self, inputs: SegmentInputs) -> list[np.ndarray]:
        ...


MANY_LABELS = 32
"""More classes than a scene's label maps separate (objects to click among): a sign of a greyscale image."""


def contiguous_labels(maps: list[np.ndarray]) -> list[np.ndarray]:
    """Renumber the values used across ``maps`` to 0..C-1 (0 stays background; 0/255 masks become 0/1)."""
    values = np.unique(np.concatenate([np.unique(m[m != IGNORE]) for m in maps]))
    values = values[values != 0]
    lut = {int(v): i + 1 for i, v in enumerate(values)}
    out = []
    for m in maps:
        r = np.zeros_like(m)
        r[m == IGNORE] = IGNORE
        for v, i in lut.items():
            r[m == v] = i
        out.append(r)
    return out


@dataclass
class MaskDir:
    """Label maps from a folder of images per view (:class:`~decoupled_gaussian.io.masks.MaskFolder`); views
    without a file supervise nothing."""

    root: Path
    name: str = "masks"
    missing: list[str] = field(default_factory=list)

    def label_maps(self, inputs: SegmentInputs) -> list[np.ndarray]:
        if not self.root.is_dir():
            raise UserError(f"--masks {self.root}: not a folder")
        read = MaskFolder(self.root).read(inputs.cameras)
        self.missing = [cam.name for cam, m in zip(inputs.cameras, read) if m is None]
        maps = [np.full((cam.height, cam.width), IGNORE, np.int64) if m is None else m
                for cam, m in zip(inputs.cameras, read)]
        if len(self.missing) == len(inputs.cameras):
            raise UserError(f"--masks {self.root}: no mask file for any view (looked for <image stem>.png "
                            f"or <camera name>.png, e.g. {inputs.cameras[0].name}.png)")
        if self.missing:
            log.warn(f"--masks {self.root}: {len(self.missing)} views have no mask and supervise nothing")
        labels = contiguous_labels(maps)
        classes = 1 + max(int(m.max(initial=0)) for m in labels)
        if classes > MANY_LABELS:
            log.warn(f"--masks {self.root}: the label maps hold {classes} distinct values, each trained as a class; "
                     "a greyscale or anti-aliased mask has one per grey level (a label map: 0 for the background, "
                     "one value per object)")
        return labels


# ---------------------------------------------------------------- click + GrabCut


def _disc(shape: tuple[int, int], x: float, y: float, r: int) -> np.ndarray:
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (u + 0.5 - x) ** 2 + (v + 0.5 - y) ** 2 <= max(r, 0.5) ** 2


def discontinuities(depth: np.ndarray, normal: np.ndarray, alpha: np.ndarray, rel_depth: float = 0.03,
                    angle_deg: float | None = 35.0) -> np.ndarray:
    """``[H, W]`` bool: pixels next to a depth jump (relative), a normal crease (unless ``angle_deg`` is
    None), or the edge of coverage.

    Creases separate an object from its support when nothing else does. With a plane prior the plane does
    that, and creases inside the object (the duck's neck) would cut the click's region in two."""
    d = np.where(alpha > 0.5, depth, 0.0)
    n = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    cos_max = np.cos(np.radians(angle_deg if angle_deg is not None else 0.0))
    edges = alpha <= 0.5
    for axis in (0, 1):
        a, b = [slice(None)] * 2, [slice(None)] * 2
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        da, db = d[tuple(a)], d[tuple(b)]
        jump = np.abs(da - db) > rel_depth * np.maximum(np.minimum(da, db), 1e-9)
        e = jump
        if angle_deg is not None:
            e = e | ((n[tuple(a)] * n[tuple(b)]).sum(-1) < cos_max)
        edges[tuple(a)] |= e
        edges[tuple(b)] |= e
    return edges


def click_seed(shape: tuple[int, int], edges: np.ndarray, clicks: list[Click], negatives: list[Click],
               radius: int, max_fraction: float = 0.25) -> np.ndarray:
    """GrabCut trimap of the clicked view: the region reached from the clicks without crossing a
    discontinuity is probable foreground (a window round the clicks if that region floods the image, or is
    smaller than a quarter of the window, as noisy depth makes it),
    the clicks are certain foreground, negative clicks' regions and the image border certain background."""
    gc = np.full(shape, cv2.GC_PR_BGD, np.uint8)
    free = (~edges).astype(np.uint8)
    _, labels = cv2.connectedComponents(free, connectivity=4)
    region = np.zeros(shape, bool)
    for c in clicks:
        x, y = c.pixel()
        if free[y, x]:
            region |= labels == labels[y, x]
    window = max(4, int(0.1 * min(shape)))
    if not np.pi * window ** 2 / 4 <= region.sum() <= max_fraction * region.size:  # flooded, or cut off by noise
        region = np.zeros(shape, bool)
        for c in clicks:
            region |= _disc(shape, c.x, c.y, window)
    gc[region] = cv2.GC_PR_FGD
    gc[negative_regions(labels, clicks, negatives, max_fraction)] = cv2.GC_BGD
    gc[[0, -1], :] = cv2.GC_BGD
    gc[:, [0, -1]] = cv2.GC_BGD
    return mark_clicks(gc, clicks, negatives, radius)


def negative_regions(labels: np.ndarray, clicks: list[Click], negatives: list[Click],
                     max_fraction: float = 0.25) -> np.ndarray:
    """``[H, W]`` bool: the discontinuity-bounded regions (``labels``, 0 = edge) under the negative clicks that
    hold no positive click and are not most of the image. A negative click means "that thing", not "that pixel"."""
    keep = {int(labels[c.pixel()[1], c.pixel()[0]]) for c in clicks}
    out = np.zeros(labels.shape, bool)
    for c in negatives:
        x, y = c.pixel()
        lab = int(labels[y, x])
        region = labels == lab
        if lab > 0 and lab not in keep and region.sum() <= max_fraction * region.size:
            out |= region
    return out


def mark_clicks(seed: np.ndarray, clicks: list[Click], negatives: list[Click], radius: int) -> np.ndarray:
    """The trimap with discs round the clicks set to certain foreground, round negative clicks to background."""
    for group, value in ((clicks, cv2.GC_FGD), (negatives, cv2.GC_BGD)):
        for c in group:
            seed[_disc(seed.shape, c.x, c.y, radius)] = value
    return seed


def mask_seed(rendered: np.ndarray, inner: int = 2, band: int | None = None) -> np.ndarray:
    """GrabCut trimap around a rendered mask: its eroded core certain, its rim and a band outside uncertain.

    The band defaults to the mask's equivalent radius (at least 6 px): a mask
    lifted from views on one side covers only part of the object seen from the
    other side, and GrabCut may only grow it into the uncertain band.
    """
    m = rendered.astype(np.uint8)
    if band is None:
        band = max(6, int(round(np.sqrt(m.sum() / np.pi))))
    core = cv2.erode(m, np.ones((2 * inner + 1,) * 2, np.uint8)) > 0
    outer = cv2.dilate(m, np.ones((2 * band + 1,) * 2, np.uint8)) > 0
    gc = np.full(m.shape, cv2.GC_BGD, np.uint8)
    gc[outer] = cv2.GC_PR_BGD
    gc[rendered] = cv2.GC_PR_FGD
    gc[core] = cv2.GC_FGD
    return gc


def grabcut(image: np.ndarray, seed: np.ndarray, iterations: int, seed_rng: int = 0) -> np.ndarray:
    """Foreground ``[H, W]`` bool of OpenCV GrabCut from a trimap; the components touching a certain or
    probable foreground seed pixel only. A trimap without foreground gives an empty mask."""
    fg_seed = (seed == cv2.GC_FGD) | (seed == cv2.GC_PR_FGD)
    if not fg_seed.any():
        return np.zeros(seed.shape, bool)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    mask = seed.copy()
    cv2.setRNGSeed(seed_rng)
    img8 = (np.clip(image, 0, 1) * 255).round().astype(np.uint8)[..., ::-1].copy()
    try:
        cv2.grabCut(img8, mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # a trimap without any background sample: keep the seed as it is
        return fg_seed
    fg = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    n, labels = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
    touching = np.unique(labels[fg & ((seed == cv2.GC_FGD) | (seed == cv2.GC_PR_FGD))])
    return np.isin(labels, touching[touching > 0])


def lift_masks(cloud: GaussianCloud, cameras: list[Camera], masks: dict[int, np.ndarray],
               depths: dict[int, np.ndarray], rel_tol: float = 0.03) -> torch.Tensor:
    """``[N]`` float object vote: among the views in ``masks`` where a Gaussian's centre is visible (its
    camera z within ``rel_tol`` of the rendered depth at its pixel), the fraction whose mask holds it."""
    means = cloud.means.detach().cpu().numpy().astype(np.float64)
    inside = np.zeros(len(means))
    seen = np.zeros(len(means))
    for i, mask in masks.items():
        col, row, z, ok = cameras[i].pixels(means)
        d = depths[i][row, col]
        visible = ok & (d > 0) & (z <= d * (1 + rel_tol))
        seen += visible
        inside += visible & mask[row, col]
    return torch.as_tensor(np.where(seen > 0, inside / np.maximum(seen, 1), 0.0), dtype=torch.float32)


@dataclass
class _ViewRender:
    mask: np.ndarray  # [H, W] bool: rendered object label ≥ 0.5
    depth: np.ndarray  # [H, W] expected depth (0 where uncovered)
    normal: np.ndarray  # [H, W, 3]
    alpha: np.ndarray  # [H, W]
    median_depth: np.ndarray  # [H, W] the median Gaussian's depth (0 where T stays ≥ 0.5): floaters don't move it


def render_labels(cloud: GaussianCloud, labels: torch.Tensor, cam: Camera) -> _ViewRender:
    """The α-blended object label, depth, normal and alpha of one view, in one rasterizer pass."""
    with torch.no_grad():
        out = render_planar(cloud.means, cloud.quats, cloud.scales, cloud.opacities,
                            labels[:, None].to(cloud.means), cam)
    alpha = out.alpha[..., 0].cpu().numpy()
    depth = (out.meta["depth"][..., 0] / out.alpha[..., 0].clamp_min(1e-6)).cpu().numpy()
    return _ViewRender(out.image[..., 0].cpu().numpy() >= 0.5, np.where(alpha > 0.5, depth, 0.0),
                       out.normal.cpu().numpy(), alpha, out.median_depth[..., 0].cpu().numpy())


def backproject(depth: np.ndarray, cam: Camera) -> np.ndarray:
    """World points ``[H, W, 3]`` of a camera-z ``depth [H, W]`` map, at pixel centres."""
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    return cam.backproject(u, v, depth)


@dataclass
class PlanePrior:
    """The dominant plane the clicked object sticks out of (the duck's table, the fox's wall).

    GrabCut separates by colour, and a fox is the colour of its wallpaper:
    a mask that leaks onto the wall is lifted onto wall Gaussians, rendered
    into the other views and grows there. Height above the plane does not
    share that ambiguity, so pixels and Gaussians on (or behind) the plane
    are background whatever their colour. ``tolerance`` is a fraction of the
    click's height, so the object's contact rim is uncertain rather than lost.
    """

    normal: np.ndarray  # [3] unit, towards the clicked camera
    offset: float
    tolerance: float  # world units
    click_height: float
    inliers: int  # RANSAC inliers among the candidates
    candidates: int
    threshold: float = 0.0  # the RANSAC inlier distance: what lies this close to the plane is the plane

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed height ``[...]`` of ``points [..., 3]`` above the plane (positive on the cameras' side)."""
        return points @ self.normal + self.offset

    def pixel_heights(self, render: _ViewRender, cam: Camera) -> np.ndarray:
        """``[H, W]`` height of each pixel's surface (its median Gaussian's depth) above the plane; -inf where none."""
        return np.where(render.median_depth > 0, self.height(backproject(render.median_depth, cam)), -np.inf)

    def to_json(self) -> dict:
        return {"normal": self.normal.tolist(), "offset": float(self.offset), "tolerance": self.tolerance,
                "click_height": self.click_height, "inliers": self.inliers, "candidates": self.candidates,
                "ransac_threshold": self.threshold}


def drop_unlabelled(selected: torch.Tensor, source: LabelSource, inputs: SegmentInputs | None = None,
                    labels: list[np.ndarray] | None = None, object_class: int | None = None) -> torch.Tensor:
    """``selected [N]`` minus the Gaussians the source's label maps leave out wherever they are seen: features
    trained on 2D labels, smoothed over 3D neighbours, still pick a few wall and frame Gaussians the colour of
    the object (fox: 116 never inside a click mask), large Gaussians under the support (bonsai: the cloth's
    draped side, below the table top) and far floaters (a resampled 200k bonsai from a folder of masks: a tenth
    of the selection, up to 19 units out). Gaussians no view sees near the object, such as its hidden contact
    cap, stay. A source that knows them says so (``unlabelled``: the click masks'); for the others (a folder of
    masks, SAM 2) ``labels`` with ``object_class`` give them (:func:`masks_left_out`)."""
    unlabelled = getattr(source, "unlabelled", None)
    if unlabelled is None and labels is not None and object_class is not None:
        unlabelled = masks_left_out(inputs, labels, object_class)
    if unlabelled is None:
        return selected
    return selected & ~torch.as_tensor(unlabelled, device=selected.device)


def hull_share(points: np.ndarray, cameras: list[Camera], masks: dict[int, np.ndarray],
               min_views: int = 3) -> np.ndarray:
    """``[M]``: of the views in ``masks`` that ``points [M, 3]`` project into, the share whose mask holds them,
    seen or hidden (the visual hull's test); 0 for points in fewer than ``min_views`` of them."""
    inside = np.zeros(len(points))
    framed = np.zeros(len(points))
    for i, mask in masks.items():
        col, row, _, ok = cameras[i].pixels(points)
        framed += ok
        inside += ok & mask[row, col]
    return np.where(framed >= min_views, inside / np.maximum(framed, 1), 0.0)


def masks_rule_out(cloud: GaussianCloud, cameras: list[Camera], masks: dict[int, np.ndarray],
                   depths: dict[int, np.ndarray], config: SegmentConfig, chosen: np.ndarray | None = None
                   ) -> np.ndarray:
    """``[N]`` bool: the Gaussians seen in the views of ``masks`` but inside them in fewer than
    ``label_veto`` of those views, and those beyond ``selection_reach`` of what the masks lift (``chosen``; by
    default the Gaussians inside the masks in at least half the views that see them and in at least half the
    views they project into, :func:`hull_share`: a floater that one or two views see against the object passes
    the first test, not the second)."""
    means = cloud.means.detach().cpu().numpy().astype(np.float64)
    inside = lift_masks(cloud, cameras, masks, depths, config.lift_depth_tolerance).numpy()
    out = np.zeros(len(means), bool)
    if config.label_veto > 0:
        seen = lift_masks(cloud, cameras, {i: np.ones_like(m) for i, m in masks.items()}, depths,
                          config.lift_depth_tolerance).numpy() > 0
        out |= seen & (inside < config.label_veto)
    if chosen is None:
        chosen = (inside >= 0.5) & (hull_share(means, cameras, masks) >= 0.5)
    if chosen.any():
        centre, radius = object_ball(means[chosen], config.selection_reach)
        out |= np.linalg.norm(means - centre, axis=1) > radius
    return out


def masks_left_out(inputs: SegmentInputs, labels: list[np.ndarray], object_class: int) -> np.ndarray:
    """:func:`masks_rule_out` of the label maps' ``object_class``, in every view they supervise."""
    cloud, cams = inputs.cloud, inputs.cameras
    views = [i for i, lab in enumerate(labels) if (lab != IGNORE).any()]
    depths = {i: render_labels(cloud, torch.zeros(len(cloud)), cams[i]).depth for i in views}
    return masks_rule_out(cloud, cams, {i: labels[i] == object_class for i in views}, depths, inputs.config)


def fit_plane_prior(render: _ViewRender, cam: Camera, clicks: list[Click], rough: np.ndarray,
                    config: SegmentConfig, extent: float, up: np.ndarray | None = None) -> PlanePrior | None:
    """RANSAC plane of the clicked view's surface outside the rough object mask ``rough`` and within
    ``plane_search_scale`` × its radius of the click; ``None`` (with a warning) when the click lies on it.

    With ``up`` (the cameras' up), a level plane under the click comes first: fitted to the surface below the
    click whose normals face up, kept when it faces up too, the click stands above it and it is a surface, not a ledge
    (``plane_level_min_fraction``). Otherwise the dominant plane."""
    pts, covered = backproject(render.median_depth, cam), render.median_depth > 0
    near_click = np.zeros(covered.shape, bool)
    for c in clicks:
        near_click |= _disc(covered.shape, c.x, c.y, max(config.click_radius, 1))
    if not (near_click & covered).any():
        return None
    anchor = np.median(pts[near_click & covered], axis=0)
    obj = rough & covered
    radius = float(np.percentile(np.linalg.norm(pts[obj] - anchor, axis=-1), 95)) if obj.any() else np.inf
    cand = covered & ~rough & (np.linalg.norm(pts - anchor, axis=-1) <= config.plane_search_scale * radius)
    if cand.sum() < 100:
        cand = covered & ~rough
    threshold = config.ransac_distance * extent
    if cand.sum() < 100:
        log.warn("plane prior: too little surface outside the click's rough mask to fit a plane; prior off")
        return None

    def fit(points: np.ndarray) -> PlanePrior:
        normal, offset, inl = ransac_plane(points, cam.center, threshold, config.ransac_iterations, config.seed)
        height = float(np.median(pts[near_click & covered] @ normal + offset))
        return PlanePrior(normal, offset, max(config.plane_tolerance * height, threshold), height, len(inl),
                          len(points), threshold)

    if up is not None and config.plane_level_deg > 0:
        cos_level = np.cos(np.radians(config.plane_level_deg))
        normals = render.normal @ cam.world_to_camera[:3, :3]  # camera frame to world
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-9)
        # facing up (a floor or a table top, not a ceiling) and lower than the click: the object's own level
        # faces (bonsai: the pot's rim and soil, above a click on its side) are not what it stands on, and a
        # small rough mask leaves them among the candidates
        level = cand & (normals @ up >= cos_level) & ((pts - anchor) @ up < -threshold)
        if level.sum() >= 100:
            plane = fit(pts[level])
            if plane.normal @ up >= cos_level and plane.click_height > 2 * threshold \
                    and plane.inliers >= config.plane_level_min_fraction * cand.sum():
                return plane
    plane = fit(pts[cand])
    if plane.click_height <= 2 * threshold:
        log.warn(f"plane prior: the click lies on the dominant plane (height {plane.click_height:.3g}); prior off")
        return None
    return plane


def plane_trimap(seed: np.ndarray, heights: np.ndarray, edges: np.ndarray, plane: PlanePrior,
                 config: SegmentConfig, rendered: np.ndarray | None = None,
                 reach: np.ndarray | None = None) -> np.ndarray:
    """The trimap with the plane's verdicts: on-plane pixels certain background beyond ``plane_margin`` of
    the probable object (its contact rim stays for GrabCut), and probable-object pixels that stand well off the
    plane (``plane_certain_height``), reached without crossing a depth edge, certain foreground.

    With ``rendered`` (a mask lifted from other views) and ``reach`` (pixels whose surface lies within the
    lifted object's ball), the off-plane regions next to the mask join the probable object first, inside
    ``reach``: parts the clicked view never saw (the fox's chest, a ball's far side) stick out of the plane
    too, where colour alone would give them to the wallpaper.
    """
    on_plane = heights <= plane.tolerance
    free = ~on_plane & ~edges
    out = seed.copy()
    if rendered is not None:
        grow = free & reach
        _, labels = cv2.connectedComponents(grow.astype(np.uint8), connectivity=4)
        touched = np.unique(labels[(cv2.dilate(rendered.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & grow])
        out[np.isin(labels, touched[touched > 0]) & (out == cv2.GC_PR_BGD)] = cv2.GC_PR_FGD
    fg = (out == cv2.GC_FGD) | (out == cv2.GC_PR_FGD)
    out[fg & free & (heights >= config.plane_certain_height * plane.click_height)] = cv2.GC_FGD
    margin = max(1, int(round(config.plane_margin * min(seed.shape))))
    near = cv2.dilate(fg.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)) > 0
    out[on_plane & ~near] = cv2.GC_BGD
    out[on_plane & near & (out == cv2.GC_PR_FGD)] = cv2.GC_PR_BGD
    return out


def object_ball(points: np.ndarray, scale: float) -> tuple[np.ndarray, float]:
    """Centre (median) and radius (``scale`` × the 95th-percentile distance) of ``points [M, 3]``."""
    centre = np.median(points, axis=0)
    return centre, scale * float(np.percentile(np.linalg.norm(points - centre, axis=1), 95))


def click_ball(mask: np.ndarray, render: _ViewRender, cam: Camera) -> tuple[np.ndarray, float] | None:
    """Centre and lateral radius of a clicked view's object mask: the median surface point under the mask, and
    the 95th-percentile distance of the mask's pixels from it, measured across the view at its depth.

    The radius is read across the view, not along it: a leafy object's mask holds gaps where the wall behind
    shows (bonsai's canopy), and those pixels' surface lies metres behind the object, while the mask's outline
    still bounds how wide the object is. ``None`` when the mask covers no surface."""
    covered = mask & (render.median_depth > 0)
    if not covered.any():
        return None
    v, u = np.nonzero(covered)
    depth = render.median_depth[v, u]
    across = cam.backproject(u, v, np.full(len(u), np.median(depth)))
    radius = float(np.percentile(np.linalg.norm(across - np.median(across, axis=0), axis=-1), 95))
    return np.median(cam.backproject(u, v, depth), axis=0), radius


@dataclass
class ClickGrabCut:
    """SAM-free masks from clicks (positive and negative), written to ``out_dir`` for the user to edit."""

    clicks: list[Click]
    negatives: list[Click] = field(default_factory=list)
    out_dir: Path | None = None
    name: str = "click-grabcut"
    plane: PlanePrior | None = None  # the plane prior of the last run (None when off or not found)
    unlabelled: np.ndarray | None = None  # [N] bool of the last run: seen but rarely in its masks, under the plane
    # or beyond the lifted object's reach

    def label_maps(self, inputs: SegmentInputs) -> list[np.ndarray]:
        """Clicked views: colour-only GrabCut (the rough mask the plane is fitted around), then again with the
        plane prior; negative clicks' regions veto their Gaussians. Then ``grabcut_rounds`` of lift (on-plane
        Gaussians vetoed) → render into every view → plane trimap → GrabCut."""
        images = [img.cpu().numpy() for img in inputs.images]
        pos = {i: [c for c in self.clicks if c.view == i] for i in range(len(inputs.cameras))}
        neg = {i: [c for c in self.negatives if c.view == i] for i in range(len(inputs.cameras))}
        clicked = self._clicked_views(inputs, images, pos, neg)
        masks, depths, chosen = self._lift_rounds(inputs, images, pos, neg, clicked)
        self.unlabelled = self._left_out(inputs, masks, depths, chosen)
        maps = [masks[i].astype(np.int64) for i in range(len(inputs.cameras))]
        if self.out_dir is not None:
            write_masks(self.out_dir, inputs.cameras, [m > 0 for m in maps])
            if self.plane is not None:
                write_json(self.out_dir / "plane_prior.json", self.plane.to_json())
        return maps

    def _clicked_views(self, inputs: SegmentInputs, images: list[np.ndarray], pos: dict[int, list[Click]],
                       neg: dict[int, list[Click]]) -> "_ClickedViews":
        """GrabCut in each clicked view, the plane prior fitted around the first one's rough mask (``self.plane``),
        and the regions the negative clicks rule out."""
        cfg, cams, cloud = inputs.config, inputs.cameras, inputs.cloud
        views = sorted({c.view for c in self.clicks})
        renders = {i: render_labels(cloud, torch.zeros(len(cloud)), cams[i]) for i in views}
        edges = {i: discontinuities(r.depth, r.normal, r.alpha) for i, r in renders.items()}
        masks = {i: grabcut(images[i], click_seed(edges[i].shape, edges[i], pos[i], neg[i], cfg.click_radius),
                            cfg.grabcut_iterations, cfg.seed) for i in views}
        self.plane = None
        if cfg.plane_prior:
            self.plane = fit_plane_prior(renders[views[0]], cams[views[0]], pos[views[0]], masks[views[0]], cfg,
                                         scene_extent(cams), camera_up(cams))
        negatives = {}
        for i in views:
            blocked, fraction = edges[i], 0.25
            if self.plane is not None:  # the plane bounds the click's region: it may be large, it cannot flood
                heights = self.plane.pixel_heights(renders[i], cams[i])
                edges[i] = discontinuities(renders[i].depth, renders[i].normal, renders[i].alpha, angle_deg=None)
                blocked, fraction = edges[i] | (heights <= self.plane.tolerance), 0.5
                seed = click_seed(blocked.shape, blocked, pos[i], neg[i], cfg.click_radius, fraction)
                seed = plane_trimap(seed, heights, edges[i], self.plane, cfg)
                masks[i] = grabcut(images[i], mark_clicks(seed, pos[i], neg[i], cfg.click_radius),
                                   cfg.grabcut_iterations, cfg.seed)
            _, labels = cv2.connectedComponents((~blocked).astype(np.uint8), connectivity=4)
            negatives[i] = negative_regions(labels, pos[i], neg[i], fraction)
            for c in neg[i]:
                negatives[i] |= _disc(labels.shape, c.x, c.y, cfg.click_radius)
        balls = [b for b in (click_ball(masks[i], renders[i], cams[i]) for i in views) if b is not None]
        ball = None if not balls else (np.median([b[0] for b in balls], axis=0), max(b[1] for b in balls))
        return _ClickedViews(masks, {i: renders[i].depth for i in views}, negatives, ball)

    def _lift_rounds(self, inputs: SegmentInputs, images: list[np.ndarray], pos: dict[int, list[Click]],
                     neg: dict[int, list[Click]], clicked: "_ClickedViews"
                     ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], np.ndarray]:
        """``grabcut_rounds`` of lift → render into every view → GrabCut: every view's mask and depth, and the
        Gaussians the last round lifted ``[N]``."""
        cfg, cams, cloud = inputs.config, inputs.cameras, inputs.cloud
        masks, depths, negatives = clicked.masks, clicked.depths, clicked.negatives
        means = cloud.means.detach().cpu().numpy().astype(np.float64)
        vetoed = lift_masks(cloud, cams, negatives, depths, cfg.lift_depth_tolerance).numpy() > 0
        if self.plane is not None:
            vetoed |= self.plane.height(means) <= self.plane.tolerance  # on the plane: never the object
        if clicked.ball is not None:  # nor beyond the clicked masks' reach: what their gaps showed behind it
            vetoed |= np.linalg.norm(means - clicked.ball[0], axis=1) > cfg.selection_reach * clicked.ball[1]
        for _ in log.track(range(cfg.grabcut_rounds), "click masks"):
            votes = lift_masks(cloud, cams, masks, depths, cfg.lift_depth_tolerance)
            chosen = (votes.numpy() >= 0.5) & ~vetoed
            lifted = torch.as_tensor(chosen, dtype=torch.float32)
            if self.plane is not None and chosen.any():
                centre, radius = object_ball(means[chosen], cfg.plane_grow_scale)
            masks, depths = {}, {}
            for i, cam in enumerate(cams):
                r = render_labels(cloud, lifted, cam)
                depths[i] = r.depth
                seed = mask_seed(r.mask)
                if self.plane is not None and chosen.any():
                    reach = np.linalg.norm(backproject(r.median_depth, cam) - centre, axis=-1) <= radius
                    edges_i = discontinuities(r.depth, r.normal, r.alpha, angle_deg=None)
                    seed = plane_trimap(seed, self.plane.pixel_heights(r, cam), edges_i, self.plane, cfg, r.mask, reach)
                if i in negatives:
                    seed[negatives[i]] = cv2.GC_BGD
                masks[i] = grabcut(images[i], mark_clicks(seed, pos[i], neg[i], cfg.click_radius),
                                   cfg.grabcut_iterations, cfg.seed)
        return masks, depths, chosen

    def _left_out(self, inputs: SegmentInputs, masks: dict[int, np.ndarray], depths: dict[int, np.ndarray],
                  chosen: np.ndarray) -> np.ndarray:
        """``[N]`` bool, the Gaussians the masks rule out (see :func:`drop_unlabelled`)."""
        out = masks_rule_out(inputs.cloud, inputs.cameras, masks, depths, inputs.config, chosen)
        if self.plane is not None:  # nothing of the object lies under the surface it stands out of
            out |= self.plane.height(inputs.cloud.means.detach().cpu().numpy().astype(np.float64)) \
                < -self.plane.tolerance
        return out


@dataclass
class _ClickedViews:
    """The clicked views' masks and depth maps, and the regions their negative clicks rule out."""

    masks: dict[int, np.ndarray]
    depths: dict[int, np.ndarray]
    negatives: dict[int, np.ndarray]
    ball: tuple[np.ndarray, float] | None = None  # the clicked masks' centre and lateral radius (click_ball)


# ---------------------------------------------------------------- SAM2 (optional)


@dataclass
class Sam2Video:
    """SAM2's video predictor over the views in order, prompted by the clicks; needs ``sam2`` and weights."""

    checkpoint: Path | None
    config_name: str
    clicks: list[Click]
    negatives: list[Click] = field(default_factory=list)
    device: str = "cpu"
    name: str = "sam2"

    def build(self):
        """The predictor; ``checkpoint=None`` builds a randomly initialised model (tests only)."""
        problems = []
        if self.checkpoint is not None and not Path(self.checkpoint).is_file():
            problems.append(f"--sam2-checkpoint {self.checkpoint}: file not found")
        try:
            from sam2.build_sam import build_sam2_video_predictor
        except ImportError:
            problems.append("SAM2 needs the 'sam2' package (pip install sam2)")
        if problems:
            raise UserError("; ".join(problems) + "; without SAM2 use --click (GrabCut) or --masks")
        try:
            return build_sam2_video_predictor(self.config_name,
                                              None if self.checkpoint is None else str(self.checkpoint),
                                              device=self.device)
        except Exception as e:  # Hydra raises its own types for an unknown config name
            raise UserError(f"--sam2-config {self.config_name}: SAM2 could not build it "
                            f"({type(e).__name__}: {e})") from None

    def label_maps(self, inputs: SegmentInputs, predictor=None) -> list[np.ndarray]:
        predictor = predictor if predictor is not None else self.build()
        cams = inputs.cameras
        with tempfile.TemporaryDirectory(prefix="dgs_sam2_") as frames:
            for i, img in enumerate(inputs.images):
                cv2.imwrite(str(Path(frames) / f"{i:05d}.jpg"),
                            (img.cpu().numpy()[..., ::-1].clip(0, 1) * 255).round().astype(np.uint8))
            with torch.inference_mode():
                state = predictor.init_state(video_path=frames)
                for c in self.clicks + self.negatives:
                    predictor.add_new_points_or_box(inference_state=state, frame_idx=c.view, obj_id=1,
                                                    points=np.array([[c.x, c.y]], np.float32),
                                                    labels=np.array([int(c in self.clicks)], np.int32))
                maps: dict[int, np.ndarray] = {}
                start = min(c.view for c in self.clicks)
                for reverse in (False, True):
                    for idx, _, logits in predictor.propagate_in_video(state, start_frame_idx=start, reverse=reverse):
                        m = (logits[0, 0] > 0).cpu().numpy()
                        maps[int(idx)] = cv2.resize(m.astype(np.uint8), (cams[idx].width, cams[idx].height),
                                                    interpolation=cv2.INTER_NEAREST).astype(np.int64)
        return [maps.get(i, np.full((c.height, c.width), IGNORE, np.int64)) for i, c in enumerate(cams)]
