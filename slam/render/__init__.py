"""The 2DGS differentiable renderer: a PyTorch reference and its compiled CPU twin behind render()."""
from .api import render
from .se3 import se3_exp
from .types import Camera, RenderOutput, Splats

__all__ = ["Camera", "RenderOutput", "Splats", "render", "se3_exp"]
