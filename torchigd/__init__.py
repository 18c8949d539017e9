"""torchigd: differentiable rendering of triangle meshes in PyTorch, on Embree.

Gradients with respect to object and camera poses come from the interior
integral derivative: hit points move rigidly with their objects and the
pixel filter, shading and area Jacobian are differentiated along that motion;
boundary terms (occlusion silhouettes, intersection curves, shadow edges) are
added where a scene needs them (``torchigd.explain`` says which).
"""
from . import io, optim
from .camera import Camera
from .explain import Explanation, explain
from .optim import jacobian
from .query import intersect
from .rendering import Samples, gradient_image, render, shade, trace
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle
from .scene import AmbientLight, DirectionalLight, Mesh, PointLight

__all__ = ["Camera", "Mesh", "PointLight", "DirectionalLight", "AmbientLight", "Samples", "render", "trace", "shade",
           "gradient_image", "axis_angle_to_matrix", "matrix_to_axis_angle", "intersect", "io", "explain",
           "Explanation", "jacobian", "optim"]
__version__ = "0.2.0"
