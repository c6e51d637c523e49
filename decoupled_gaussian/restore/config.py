"""The decouple stage's settings in one typed config, saved in report.json (paper §4.2, suppl. B)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from .. import runtime
from ..configs import PhotometricFit, config_from_json
from ..errors import UserError

TSDF_VOXEL_BYTES = 48
"""Bytes of one voxel of Open3D's ``UniformTSDFVolume`` with RGB8 colour (:func:`proxy.fuse_tsdf`), all allocated
and zeroed when the volume is made: the process's resident memory grew by 48.0 bytes a voxel at 64³, 128³ and 256³
(``docs/decisions.md``, "Upper bounds of the decouple and segment grid sizes")."""

MAX_TSDF_RESOLUTION = 1024
"""The finest TSDF: 1024³ voxels × 48 bytes = 48 GiB, as fine as the finest Poisson grid ``poisson_depth`` allows
(2^10 cells a side; the presets pair the two, and the finest preset takes 256). A finer one outgrows a workstation's
memory, and each view's integration visits every voxel; what the machine has free is checked as well."""

MAX_INPAINT_DILATION = 4096
"""The widest dilation square (its kernel is size² bytes): 4096 grows a mask by 2048 px each way, across the whole
of a 4K view; 1e5 would ask for a 10 GB kernel. The paper's is 21."""


@dataclass(frozen=True)
class TextureFitConfig(PhotometricFit):
    """Fitting Gaussians to inpainted training views: the 2D inpainter, and the photometric loss, learning rates
    and SH degree of :class:`PhotometricFit` (the restored Gaussians' bands above 0 start at zero).

    Our restoration and the benchmark's VR-GS baseline both inherit these fields, so the baseline is fitted
    under the same settings as ours by construction."""

    inpaint_dilation: int = 21
    """Side of the square kernel that dilates the object masks M_O^GT before inpainting."""
    inpainter: str = "telea"
    """'telea' (OpenCV) or 'lama' (needs lama_checkpoint)."""
    lama_checkpoint: str | None = None
    """Path of a big-lama TorchScript file, for inpainter 'lama'."""
    inpaint_radius: int = 5
    """Neighbourhood radius of OpenCV's Telea inpainting."""
    inpaint_from_support: bool = True
    """On a support plane, inpaint from the support's pixels around the object alone (see scene_texture.py);
    False: from everything around the dilated mask, as the paper."""
    support_reach: float = 3.0
    """How far around the footprint, in footprint radii, the support's surface seeds the inpainting."""


@dataclass(frozen=True)
class DecoupleConfig(TextureFitConfig):
    """Every threshold of object–scene restoration; defaults are the paper's where it gives one.

    The losses, learning rates and inpainting of the object (§4.2.3) and scene texture (§4.2.4) steps are
    :class:`TextureFitConfig`'s."""

    # --- proxy points P_O (§4.2.2)
    tsdf_resolution: int = 128
    """TSDF voxels along the side of the cube around the object's bounding box (voxel = side / this)."""
    tsdf_box_pad: float = 0.15
    """The TSDF cube is the object's bounding box enlarged by this fraction of its longest side."""
    tsdf_trunc_voxels: float = 4.0
    """TSDF truncation distance in voxels."""
    proxy_max_voxels: float = 3.0
    """A fused point farther than this many voxels from every object Gaussian is dropped (silhouette smear)."""
    silhouette_offset: bool = True
    """Move P_O along its normals by the offset whose surface silhouettes best match M_O^GT (see
    proxy.silhouette_offset). Not in the paper: its unbiased depth is exact at capture resolution, but at low
    resolution the prepared centres, and the surface fused from their depth, sit about a splat radius inside
    (``docs/decisions.md``, "The proxy points sit inside the surface")."""
    silhouette_offset_fraction: float = 1.0
    """The part of that offset P_O moves: 1 puts it on the masks' silhouettes (geometry), 0 leaves the fused
    surface. Splats at the true surface render about a blur radius fat at low resolution, so geometry and
    appearance pull apart; the default takes geometry, which the simulation collides with
    (``docs/decisions.md``, "The silhouette offset fraction")."""
    silhouette_offset_voxels: float = 4.0
    """The offset is searched in ±this many TSDF voxels ..."""
    silhouette_offset_step: float = 0.25
    """... in steps of this many voxels."""
    mask_threshold: float = 0.5
    """Accumulated object opacity above which a pixel is in the projected mask M_O^proj."""
    tsdf_depth: str = "unbiased"
    """Depth fused by the TSDF: 'unbiased' (PGSR eq. 2, blended planes) or 'median' (the plane of the Gaussian
    that takes transmittance below 0.5, as 2DGS). On the object both are off by the same, and 'median' spreads
    more: the bias is not see-through blending, and 'unbiased' stays the default (``docs/decisions.md``,
    "TSDF depth: unbiased, not median")."""

    # --- joint Poisson fields W (§4.2.1, suppl. "Joint Poisson Fields")
    poisson_depth: int = 7
    """Octree depth of screened Poisson reconstruction; its canonical grids are 2^depth cells a side (128³)."""
    poisson_threads: int = 1
    """Threads of Open3D's Poisson solver; more than the free cores makes it many times slower."""
    min_component_fraction: float = 0.01
    """Poisson mesh pieces with fewer triangles than this fraction of the largest are dropped (stray blobs)."""
    scene_grid_scale: float = 1.5
    """W_S is a cube around the object's box, this times its longest side: the scene near the object."""
    scene_input_scale: float = 3.0
    """Scene Gaussians within the object's box scaled by this feed Poisson for S (its open borders stay
    outside W_S); a whole captured room is not reconstructed."""
    min_scene_opacity: float = 0.1
    """Scene Gaussians fainter than this (floaters) do not feed Poisson for S."""
    object_grid_pad: float = 0.1
    """W_O is the cube around P_O enlarged by this fraction of its longest side."""
    band_cells: float = 1.0
    """Thickness in cells of the surface band 0.5 < X < 0.6; sets the logistic width of X (see poisson.py)."""
    band_low: float = 0.5
    """Lower bound of the scene surface band (suppl. step 1)."""
    band_high: float = 0.6
    """Upper bound of the scene surface band (suppl. step 1)."""
    curvature_tau: float = 0.1
    """τ: mean-curvature difference (1/cell) beyond which an intersecting scene surface cell is carved (step 3)."""
    conflict_iterations: int = 10
    """Repetitions of suppl. steps 1–3."""
    carved_value: float = 0.49
    """Value written into a field cell that is carved or discarded (suppl. steps 3 and 5)."""

    # --- scene patch M_S and Mesh2Gaussians (§4.2.1 (3), suppl. Mesh2Gaussians)
    patch_crop_scale: float = 1.2
    """M_S is the scene surface inside the bounding box of P_O scaled by this."""
    remesh_edge_cells: float = 1.0
    """Target edge length of the isotropic remeshing, in W_S cells."""
    remesh_iterations: int = 5
    """Isotropic remeshing iterations (:mod:`.remesh`)."""
    flat_scale: float = 1e-8
    """s1 of Mesh2Gaussians along the face normal (ε of the supplement); our rasterizer takes it as is."""

    # --- object Gaussians and UNCE carving (§4.2.3)
    object_opacity: float = 0.1
    """Initial opacity σ of the isometric object Gaussians."""
    color_neighbours: int = 15
    """Proxy points blended into an interior point's colour."""
    object_iterations: int = 3000
    """Fine-tuning steps of the object's opacity and SH (one training view each)."""
    unce_weight: float = 1e-4
    """Weight of UNCE, summed over the pixels of a view, against the mean L1/SSIM terms."""
    carve_keeps_projected: bool = True
    """Carving takes M_O^GT ∪ M_O^proj as the object's pixels. Not in the paper: one view's mask that misses a
    part (demo: GrabCut masks at 64 px drop the beak or the tail in some views) would carve that part away for
    every view, while M_O^proj is what the selected Gaussians, agreed on by all views, cover."""
    projected_min_width_px: int | None = None
    """M_O^proj adds to a view's mask only regions at least this many pixels wide (object.carving_mask; 1 adds
    all of it). None picks by where the masks came from: 3 for masks given to us (--masks, the dataset's),
    which are right at the silhouette where raw O's blur is not, so the thin band M_O^proj adds round them is
    the support's colour labelled as object; 1 for our click-GrabCut estimate, which at low resolution falls
    short of the silhouette all round, so that band is object (``docs/decisions.md``, "The carving mask's
    rim band")."""
    prune_outside_masks_only: bool = True
    """The prune takes only faint Gaussians outside the masks' visual hull (see object.py); False: every
    faint one, as the paper."""
    hull_tolerance_px: int = 1
    """A centre within this many pixels of a view's mask is not rejected by that view (the rim's rounding)."""
    prune_opacity: float = 0.05
    """Object Gaussians with σ ≤ this are removed ..."""
    prune_every: int = 100
    """... every this many steps."""
    carve_visibility_every: int = 0
    """Every this many carving steps, a visibility pass over the masked training views holds out of the fit
    the Gaussians that none of them shows (object.visibility_weights; 0: never, every step renders all of
    G_O). The surface's opacity changes as carving goes on, and with it what lies hidden behind it; a pass
    renders every view forward and back at the whole of G_O (duck/table, 128 px, 42 views: about 45 held-out
    steps' time), so every 300 steps costs some 15 % (``docs/decisions.md``, "Carving holds out what no view
    sees"). Off by default: on the demo it made carving slower and the object worse (same section); 300 on
    the 128 px duck/table made a carving step 1.78× faster."""
    carve_visibility_weight: float = 1 / 255
    """A Gaussian is held out while every view blends less than this of it, summed over the view's pixels:
    taking it out changes no view by more than one 8-bit level at one pixel, in total. Not in the paper; the
    dense interior behind an opaque surface is blended 0 (transmittance there is below the rasterizer's 1e-4)."""

    # --- scene texture (§4.2.4)
    scene_iterations: int = 1000
    """Fine-tuning steps of the patch Gaussians' opacity and SH."""
    patch_opacity: float | None = 0.99
    """The patch Gaussians' opacity, fixed while their SH is fine-tuned; None starts it at the nearest raw scene
    Gaussian's and fine-tunes it too, as the paper. The patch is one layer of faces closing a hole in an opaque
    surface, and nothing lies behind it but the background: on the bonsai the fine-tuned opacities fell to a
    median of 0.07 and the black background showed through the table top as dark shards."""

    # --- ablations (§5.3)
    proxy: bool = True
    """False (--no-proxy): Poisson for O on the object Gaussian centres instead of P_O."""
    joint: bool = True
    """False (--no-joint): independent fields, no conflict resolution."""
    drop_scene_leftovers: bool = True
    """Scene Gaussians inside the object's Poisson surface, or within `leftover_cells` outside it, are
    leftovers of an imperfect selection, not scene: they are kept out of the scene's Poisson input and
    of the restored scene (the patch covers where they were). Not in the paper; without it such leftovers
    lift the patch off the support and show as a ghost (``docs/decisions.md``, "Segmentation leftovers on
    the object's surface")."""
    leftover_cells: float = 2.0
    """How far outside the object's surface (in object-grid cells) a scene Gaussian still counts as a leftover."""
    leftover_hull_fraction: float = 0.9
    """And in at least this fraction of the views it projects into, inside the object's mask (grown by
    ``leftover_tolerance_px``): a scene Gaussian a view shows beside the object is scene, whatever X_O says."""
    leftover_tolerance_px: int = 2
    """How far outside a view's mask a leftover may project: it sits on the object's surface, and click-GrabCut
    masks fall a pixel or two short of the silhouette at low resolution (the demo's duck: 119 of its 172
    leftovers within 1 px, all 172 within 2 px; ``docs/decisions.md``)."""
    dense: bool = True
    """False (--no-dense): no interior points."""
    unce: bool = True
    """False (--no-unce): carve nothing (no UNCE term, no pruning)."""

    seed: int = 0
    """Seeds view order and random backgrounds."""

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "DecoupleConfig":
        return config_from_json(cls, data, "decouple config")

    def carving_mask_width(self, masks_estimated: bool) -> int:
        """``projected_min_width_px``, with None resolved by the masks' source."""
        if self.projected_min_width_px is not None:
            return self.projected_min_width_px
        return 1 if masks_estimated else 3

    def tsdf_bytes(self) -> int:
        """What Open3D's TSDF volume of proxy.fuse_tsdf allocates at ``tsdf_resolution``."""
        return self.tsdf_resolution ** 3 * TSDF_VOXEL_BYTES

    def check_tsdf_memory(self) -> None:
        """Refuse a TSDF finer than :data:`MAX_TSDF_RESOLUTION`, or one that needs more memory than is free (the
        volume is on the host whatever the device), before anything is allocated: Open3D zeroes every voxel when
        it makes the volume, so too large a one ends in the OOM killer, not an exception."""
        n = self.tsdf_resolution
        need = f"needs about {self.tsdf_bytes() / 1e9:.3g} GB ({n}³ voxels × {TSDF_VOXEL_BYTES} bytes in Open3D's TSDF)"
        if n > MAX_TSDF_RESOLUTION:
            raise UserError(f"decouple config: tsdf_resolution (--tsdf-resolution) {n} {need}; at most "
                            f"{MAX_TSDF_RESOLUTION} (default 128)")
        free, where = runtime.available_memory("cpu")
        if self.tsdf_bytes() > free:
            raise UserError(f"decouple config: tsdf_resolution (--tsdf-resolution) {n} {need}, more than the "
                            f"{free / 1e9:.3g} GB free ({where}); lower it (default 128)")

    def validate(self) -> None:
        if not 3 <= self.poisson_depth <= 10:
            raise UserError(f"decouple config: poisson_depth must be in 3..10, got {self.poisson_depth}")
        if not self.leftover_cells >= 0:
            raise UserError(f"decouple config: leftover_cells must be >= 0, got {self.leftover_cells}")
        if not 0 <= self.leftover_hull_fraction <= 1:
            raise UserError(f"decouple config: leftover_hull_fraction must be in [0, 1], "
                            f"got {self.leftover_hull_fraction}")
        if not 0.5 <= self.band_low < self.band_high < 1.0:
            raise UserError("decouple config: need 0.5 <= band_low < band_high < 1")
        if self.scene_input_scale < self.scene_grid_scale:
            raise UserError("decouple config: scene_input_scale must be at least scene_grid_scale")
        if self.tsdf_depth not in ("unbiased", "median"):
            raise UserError(f"decouple config: tsdf_depth must be 'unbiased' or 'median', got '{self.tsdf_depth}'")
        if not 0 <= self.silhouette_offset_fraction <= 1:
            raise UserError(f"decouple config: silhouette_offset_fraction must be in [0, 1], "
                            f"got {self.silhouette_offset_fraction}")
        if not (self.silhouette_offset_voxels >= 0 and self.silhouette_offset_step > 0):
            raise UserError("decouple config: silhouette_offset_voxels must be >= 0 and silhouette_offset_step > 0")
        if self.projected_min_width_px is not None and self.projected_min_width_px < 1:
            raise UserError(f"decouple config: projected_min_width_px must be at least 1 or null, "
                            f"got {self.projected_min_width_px}")
        self.check_tsdf_memory()
        if not self.tsdf_resolution >= 4 * self.tsdf_trunc_voxels > 0:  # the object must span more than its band
            raise UserError(f"decouple config: tsdf_resolution {self.tsdf_resolution} is too coarse: the TSDF finds a "
                            f"surface within tsdf_trunc_voxels ({self.tsdf_trunc_voxels:g}) of it, so it needs at "
                            f"least {4 * self.tsdf_trunc_voxels:g} voxels across the object's cube (default 128)")
        if self.carve_visibility_every < 0 or not self.carve_visibility_weight >= 0:
            raise UserError("decouple config: carve_visibility_every and carve_visibility_weight must be >= 0, got "
                            f"{self.carve_visibility_every} and {self.carve_visibility_weight}")
        for name in ("color_neighbours", "prune_every", "inpaint_dilation"):
            if getattr(self, name) < 1:
                raise UserError(f"decouple config: {name} must be at least 1, got {getattr(self, name)}")
        if self.inpaint_dilation > MAX_INPAINT_DILATION:
            raise UserError(f"decouple config: inpaint_dilation {self.inpaint_dilation} would need a "
                            f"{self.inpaint_dilation ** 2:.3g}-byte kernel ({self.inpaint_dilation}² px); at most "
                            f"{MAX_INPAINT_DILATION} (the paper's is 21)")
        if self.patch_opacity is not None and not 0 < self.patch_opacity < 1:
            raise UserError(f"decouple config: patch_opacity must be in (0, 1) or null, got {self.patch_opacity}")
        for name in ("object_iterations", "scene_iterations", "conflict_iterations", "hull_tolerance_px",
                     "leftover_tolerance_px"):
            if getattr(self, name) < 0:
                raise UserError(f"decouple config: {name} must be ≥ 0, got {getattr(self, name)}")
        if not self.support_reach > 1:  # the footprint itself is hidden: the seeds lie beyond it
            raise UserError(f"decouple config: support_reach must be > 1 (footprint radii), got {self.support_reach}")
        if self.inpainter not in ("telea", "lama"):
            raise UserError(f"--inpainter must be 'telea' or 'lama', got '{self.inpainter}'")
        if self.inpainter == "lama" and not self.lama_checkpoint:
            raise UserError("--inpainter lama needs --lama-checkpoint PATH (big-lama TorchScript file)")
