"""torchigd: differentiable rendering of triangle meshes in PyTorch, on Embree.

Gradients with respect to object and camera poses come from the interior
integral derivative: hit points move rigidly with their objects and the
pixel filter, shading and area Jacobian are differentiated along that motion;
boundary terms (occlusion silhouettes, shadow edges) are added where a scene
needs them (``torchigd.explain`` says which).
"""
from . import io
from .camera import Camera
from .explain import Explanation, explain
from .params import axis_angle_to_matrix
from .query import intersect
from .rendering import Samples, gradient_image, render, shade, trace
from .scene import Mesh, PointLight

__all__ = ["Camera", "Mesh", "PointLight", "Samples", "render", "trace", "shade", "gradient_image",
           "axis_angle_to_matrix", "intersect", "io", "explain", "Explanation"]
__version__ = "0.1.0"
