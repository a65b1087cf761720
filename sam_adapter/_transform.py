"""The one coordinate transform between original image pixels and SAM's square model frame.

SAM resizes an image so its longest side is ``target_length`` (1024), pads it bottom/right to a
square, and works in that frame. Every path (image, points, boxes, masks) goes through
:class:`ResizeLongestSide` so they all agree.

Conventions: pixel coordinates are ``(x, y)`` = (column, row) in pixels of the image the caller
passed to ``encode``/``set_image``; sizes are ``(H, W)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class ResizeLongestSide:
    """Resize so the longest side is ``target_length``; map coordinates and masks both ways.

    Stateless apart from ``target_length``: the per-image state is the original size ``(H, W)``
    that each method takes, so one instance serves any number of images of any size.
    """

    target_length: int = 1024

    def get_preprocess_shape(self, original_size: tuple[int, int]) -> tuple[int, int]:
        """(H, W) of the resized image before padding; the longest side becomes ``target_length``."""
        h, w = int(original_size[0]), int(original_size[1])
        if h <= 0 or w <= 0:
            raise ValueError(f"image size must be positive, got (H, W) = ({h}, {w})")
        scale = self.target_length / max(h, w)
        # at least one pixel: a 1 x 2049 strip would otherwise round to height 0
        return max(1, int(h * scale + 0.5)), max(1, int(w * scale + 0.5))

    def apply_image(self, image: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """Resize an (H, W, 3) image; area filter when shrinking (anti-aliased), linear when growing.

        Returns (h, w, 3) of the same dtype with ``max(h, w) == target_length``.
        """
        h, w = self.get_preprocess_shape(image.shape[:2])
        if (h, w) == image.shape[:2]:
            return image
        shrinking = h * w < image.shape[0] * image.shape[1]
        interp = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        return cv2.resize(image, (w, h), interpolation=interp)

    def apply_coords(
        self, coords: npt.ArrayLike, original_size: tuple[int, int]
    ) -> npt.NDArray[np.float32]:
        """Map (..., 2) x,y pixel coordinates of the original image into the model frame."""
        coords = np.array(coords, dtype=np.float32, copy=True)
        if coords.shape[-1:] != (2,):
            raise ValueError(f"coordinates must have shape (..., 2) as x, y; got {coords.shape}")
        new_h, new_w = self.get_preprocess_shape(original_size)
        coords[..., 0] *= new_w / original_size[1]
        coords[..., 1] *= new_h / original_size[0]
        return coords

    def unapply_coords(
        self, coords: npt.ArrayLike, original_size: tuple[int, int]
    ) -> npt.NDArray[np.float32]:
        """Inverse of :meth:`apply_coords`: model-frame (..., 2) x,y back to original pixels."""
        coords = np.array(coords, dtype=np.float32, copy=True)
        new_h, new_w = self.get_preprocess_shape(original_size)
        coords[..., 0] *= original_size[1] / new_w
        coords[..., 1] *= original_size[0] / new_h
        return coords

    def apply_boxes(
        self, boxes: npt.ArrayLike, original_size: tuple[int, int]
    ) -> npt.NDArray[np.float32]:
        """Map (..., 4) x0,y0,x1,y1 boxes of the original image into the model frame."""
        boxes = np.asarray(boxes, dtype=np.float32)
        if boxes.shape[-1:] != (4,):
            raise ValueError(f"boxes must have shape (..., 4) as x0, y0, x1, y1; got {boxes.shape}")
        corners = self.apply_coords(boxes.reshape(-1, 2, 2), original_size)
        return corners.reshape(boxes.shape)

    def postprocess_masks(
        self,
        low_res: npt.NDArray[np.float32],
        original_size: tuple[int, int],
    ) -> npt.NDArray[np.float32]:
        """Upscale (M, h, w) low-resolution logits of the padded square to (M, H, W) original size.

        Same steps as segment-anything: bilinear to the padded square, crop the padding, bilinear
        to the original size. Logits stay logits (threshold at 0 for a mask).
        """
        low_res = np.asarray(low_res, dtype=np.float32)
        if low_res.ndim != 3:
            raise ValueError(f"low_res must be (M, h, w), got shape {low_res.shape}")
        in_h, in_w = self.get_preprocess_shape(original_size)
        size = self.target_length
        out = np.empty((low_res.shape[0], int(original_size[0]), int(original_size[1])), np.float32)
        for m, logits in enumerate(low_res):
            square = cv2.resize(logits, (size, size), interpolation=cv2.INTER_LINEAR)
            out[m] = cv2.resize(
                np.ascontiguousarray(square[:in_h, :in_w]),
                (int(original_size[1]), int(original_size[0])),
                interpolation=cv2.INTER_LINEAR,
            )
        return out
