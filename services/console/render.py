"""What the console draws for the page, apart from the bridge: the mask's outline, the wrist
frame as JPEG, the base's map as a PNG (``protocol.Map``)."""

from __future__ import annotations

import base64

import cv2
import numpy as np

from common.schemas import OccupancyGridMap, Pose2D
from services.console.protocol import Map, Pose


def outline(mask: np.ndarray, max_points: int = 200) -> list[list[float]]:
    """The mask's largest outer contour as ``[[x, y], ...]`` pixels, simplified to at most
    ``max_points`` points (empty for an empty mask)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    contour = max(contours, key=cv2.contourArea)
    epsilon = 1.0
    while len(contour) > max_points:
        contour = cv2.approxPolyDP(contour, epsilon, True)
        epsilon *= 1.5
    return [[float(x), float(y)] for x, y in contour.reshape(-1, 2)]


def jpeg(color_rgb: np.ndarray, quality: int) -> bytes | None:
    """The frame's colour image as JPEG bytes; None if OpenCV could not encode it."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(color_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return data.tobytes() if ok else None


def map_message(grid: OccupancyGridMap, pose: Pose2D | None = None, target_xy_m=None) -> Map:
    """The base's map as a PNG (data URL; unknown grey, free white, occupied black, row 0 at the
    bottom) with what the page needs to draw the pose and path on it."""
    cells = grid.cells
    image = np.full(cells.shape, 128, np.uint8)
    image[cells == 0] = 255
    image[cells >= 50] = 0
    ok, png = cv2.imencode(".png", np.flipud(image))
    path = grid.path_xy_m.reshape(-1, 2).tolist() if grid.path_xy_m is not None else []
    return Map(png="data:image/png;base64," + base64.b64encode(png.tobytes()).decode() if ok else None,
               resolution_m=grid.resolution_m, origin=(grid.origin_x_m, grid.origin_y_m), height=int(cells.shape[0]),
               pose=Pose(**pose.model_dump()) if pose is not None else None, path=path,
               target=(float(target_xy_m[0]), float(target_xy_m[1])) if target_xy_m is not None else None)
