"""The renderer's inputs and outputs: splats, a pinhole camera with its pose, the rendered images."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Splats:
    """2D Gaussian surfels. Any tensor may require grad; quaternions are normalised inside render.

    means (N,3) world centres, quats (N,4) wxyz world rotation R = [t_u, t_v, t_n],
    scales (N,2) s_u, s_v > 0, colors (N,3) RGB, opacities (N,) in (0, 1).
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    colors: torch.Tensor
    opacities: torch.Tensor

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def validate(self) -> None:
        n = len(self)
        shapes = {"means": (n, 3), "quats": (n, 4), "scales": (n, 2), "colors": (n, 3), "opacities": (n,)}
        for name, shape in shapes.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"Splats.{name} has shape {tuple(t.shape)}, expected {shape}")
            if t.dtype != self.means.dtype or t.device != self.means.device:
                raise ValueError(f"Splats.{name} is {t.dtype} on {t.device}; all splat tensors must match means "
                                 f"({self.means.dtype} on {self.means.device})")
        if self.means.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"Splats must be float32 or float64, got {self.means.dtype}")


@dataclass
class Camera:
    """Pinhole camera. Pixel centres lie at integer coordinates (OpenCV): pixel (i, j) is the point
    x = i, y = j of the image plane, so cx = (width - 1) / 2 is the centre of the image.

    world_to_camera is T_cw (4,4): x_cam = R_cw x_world + t_cw; camera looks along +z, y down.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_camera: torch.Tensor

    @classmethod
    def from_intrinsics(cls, intrinsics, world_to_camera: torch.Tensor) -> "Camera":
        """Camera from a slam.types.Intrinsics and a (4,4) world-to-camera pose."""
        i = intrinsics
        return cls(i.fx, i.fy, i.cx, i.cy, i.width, i.height, world_to_camera)

    def validate(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"Camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"Camera focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if tuple(self.world_to_camera.shape) != (4, 4):
            raise ValueError(f"Camera.world_to_camera has shape {tuple(self.world_to_camera.shape)}, expected (4, 4)")


@dataclass
class RenderOutput:
    """Rendered images (H,W,...) and per-splat results (N,).

    color Σ w·c, depth Σ w·z / opacity (0 where nothing was hit) with z the camera-space depth of the
    ray–splat intersection, normal Σ w·t_n in camera space (not normalised, not flipped towards the
    camera, so back-facing splats give n·ray > 0), opacity Σ w, contribution C_k = Σ_p w_k(p)
    (no gradient), visible: the splat survived culling and its support box overlaps the image.
    """

    color: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    opacity: torch.Tensor
    contribution: torch.Tensor
    visible: torch.Tensor
