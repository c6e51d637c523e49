"""The benchmark's vocabulary: the methods it compares and the metrics it reports for each.

The runner fills its results under these names and the report lays them out,
so they live here, below both, and neither module imports the other for them.
"""
from __future__ import annotations

METHODS = ("ours", "physgaussian", "gic", "vrgs", "ours_no_dense", "ours_no_proxy", "ours_no_joint", "ours_no_unce")
METRICS = ("scene_psnr_mask", "scene_ssim_mask", "scene_psnr_full", "scene_cd", "object_psnr", "object_ssim",
           "object_cd", "sim_psnr", "sim_ssim", "sim_flow_epe", "rest_pos_err", "rest_rot_err_deg", "seconds")
LPIPS_METRICS = ("scene_lpips_mask", "object_lpips", "sim_lpips")
"""Measured unless LPIPS is turned off (``--no-lpips``)."""
FID_METRICS = ("scene_fid_mask", "object_fid", "sim_fid", "sim_motion_fid")
"""Measured only with the Inception weights given (``--fid-weights``)."""
ABLATIONS = {"ours": {}, "ours_no_dense": {"dense": False}, "ours_no_proxy": {"proxy": False},
             "ours_no_joint": {"joint": False}, "ours_no_unce": {"unce": False}}
"""Our method and its ablations: DecoupleConfig switches (§5.3)."""
BASELINES = ("physgaussian", "gic", "vrgs")
