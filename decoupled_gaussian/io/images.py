"""Loading a camera's image and mask as the camera sees them; writing the contact sheets stages leave.

Images are resized to the camera's resolution when a downscaled dataset has no
``images_N/`` folder, and undistorted with OpenCV when the camera carries
distortion coefficients, so every stage sees ideal pinhole images.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .. import log
from ..cameras import Camera
from ..errors import UserError
from .atomic import atomic_path

if TYPE_CHECKING:
    import torch

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""Photo file types the loaders and ``dgs sfm`` look for (lower case)."""


def _read(path: Path, flags: int) -> np.ndarray:
    if not Path(path).exists():
        raise UserError(f"{path}: image file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise UserError(f"{path}: not a readable image")
    return img


def within_a_pixel(size: tuple[int, int], declared: tuple[int, int]) -> bool:
    return abs(size[0] - declared[0]) <= 1 and abs(size[1] - declared[1]) <= 1


def same_aspect(size: tuple[int, int], declared: tuple[int, int]) -> bool:
    """Whether ``size`` is ``declared`` scaled by one factor, to within the rounding of each side."""
    (w, h), (dw, dh) = size, declared
    return max((w - 1) / dw, (h - 1) / dh) <= min((w + 1) / dw, (h + 1) / dh)


def _to_camera(img: np.ndarray, cam: Camera, interpolation: int) -> np.ndarray:
    if img.shape[1] != cam.width or img.shape[0] != cam.height:
        img = cv2.resize(img, (cam.width, cam.height), interpolation=interpolation)
    if cam.distortion is not None:
        # OpenCV puts pixel centres at integer coordinates; ours (COLMAP, gsplat) at +0.5.
        k = cam.K - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        map1, map2 = cv2.initUndistortRectifyMap(k, np.asarray(cam.distortion), None, k, (cam.width, cam.height),
                                                 cv2.CV_32FC1)
        img = cv2.remap(img, map1, map2, interpolation, borderMode=cv2.BORDER_REPLICATE)
    return img


def load_image(cam: Camera) -> np.ndarray:
    """RGB float32 image ``[H, W, 3]`` in [0, 1]."""
    if cam.image_path is None:
        raise UserError(f"camera '{cam.name}' has no image")
    img = _read(cam.image_path, cv2.IMREAD_COLOR)
    img = _to_camera(img, cam, cv2.INTER_AREA if img.shape[1] > cam.width else cv2.INTER_LINEAR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def load_images(cameras: list[Camera]) -> list[torch.Tensor]:
    """Every camera's image as a torch tensor ``[H, W, 3]``, with a progress bar."""
    import torch  # here, not at the top: the dataset loaders read IMAGE_SUFFIXES without needing torch

    return [torch.from_numpy(load_image(c)) for c in log.track(cameras, "loading images")]


def load_mask(cam: Camera) -> np.ndarray:
    """Integer label map ``[H, W]`` (0 = background); nearest-neighbour resampled when the mask is the view's
    size scaled by one factor (a mask of another aspect ratio is refused, naming the file)."""
    if cam.mask_path is None:
        raise UserError(f"camera '{cam.name}' has no mask")
    img = _read(cam.mask_path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[..., 0]
    size, view = (img.shape[1], img.shape[0]), (cam.width, cam.height)
    if not within_a_pixel(size, view) and not same_aspect(size, view):  # resampled, the object would move
        raise UserError(f"{cam.mask_path}: the mask is {size[0]}x{size[1]} but view '{cam.name}' is "
                        f"{view[0]}x{view[1]}, another aspect ratio")
    return _to_camera(img, cam, cv2.INTER_NEAREST).astype(np.int64)


def write_contact_sheet(path: Path, tiles: list[np.ndarray], labels: list[str] | None = None, columns: int = 4,
                        tile_size: tuple[int, int] | None = None) -> Path:
    """RGB uint8 ``tiles`` in rows of ``columns``, left to right, as one PNG: a stage's output at a glance.

    Tiles are resized to ``tile_size`` (width, height; the first tile's size by default), nearest-neighbour
    when enlarged so that small renders stay sharp, area-averaged when shrunk. Cells after the last tile stay
    black. ``labels`` are written in each tile's top-left corner.
    """
    w, h = tile_size or (tiles[0].shape[1], tiles[0].shape[0])
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * h, min(columns, len(tiles)) * w, 3), np.uint8)
    for k, tile in enumerate(tiles):
        if tile.shape[:2] != (h, w):
            tile = cv2.resize(tile, (w, h), interpolation=cv2.INTER_NEAREST if tile.shape[0] < h else cv2.INTER_AREA)
        if labels is not None:
            tile = tile.copy()  # the caller's image stays unlabelled
            cv2.putText(tile, labels[k], (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        r, c = divmod(k, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    with atomic_path(path) as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return path
