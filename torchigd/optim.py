"""Second-order pose solvers on exact forward-mode Jacobians.

``LevenbergMarquardt`` minimises half the squared norm of a residual (an
image difference, over any views and outputs) by damped Gauss-Newton steps.
Its Jacobian comes from ``torchigd.jacobian``: the forward-mode derivative
along every parameter direction in one pass over the samples (the K-tangent
kernel), which is what makes a Gauss-Newton step cost about one gradient.
"""
from __future__ import annotations

import math

import torch

F64 = torch.float64


def jacobian(fn, params):
    """Jacobians of ``fn(*params)`` with respect to each tensor of ``params``, by forward mode:
    a list of tensors shaped ``output.shape + param.shape``. For a torchigd render all the
    directions go through the renderer in one pass (torch.func.jacfwd uses the same path)."""
    params = list(params)
    return list(torch.func.jacfwd(fn, argnums=tuple(range(len(params))))(*params))


ROBUST = ("l2", "huber", "geman_mcclure")
# The damping's ceiling (relative to the diagonal of J^T J): a step damped more is below float64's
# resolution of the params.
MAX_DAMPING = 1e16


def _robust_weights(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """IRLS weights w(r) so that sum w r^2 / 2 has the robust loss's gradient at r."""
    if kind == "l2":
        return torch.ones_like(r)
    a = r.abs() / scale
    if kind == "huber":
        return torch.where(a <= 1, torch.ones_like(a), 1 / a.clamp_min(1e-300))
    return 1 / (1 + a * a) ** 2  # Geman-McClure: rho(r) = r^2 / 2 / (1 + (r/scale)^2)


def _robust_loss(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    if kind == "l2":
        return 0.5 * (r * r).sum()
    a = r.abs() / scale
    if kind == "huber":
        return (scale * scale * torch.where(a <= 1, 0.5 * a * a, a - 0.5)).sum()
    return (0.5 * r * r / (1 + a * a)).sum()


def _pool(r: torch.Tensor, level: int) -> torch.Tensor:
    """Level ``level`` of the residual image (..., H, W, C)'s pyramid: a Gaussian blur of
    sigma 2^level pixels sampled every 2^level pixels. The blur lets a misplaced object's
    residual reach its true place (the basin of convergence grows with it)."""
    if level == 0:
        return r
    k = 2 ** level
    sigma = float(k)
    half = int(3 * sigma)
    x = torch.arange(-half, half + 1, dtype=r.dtype, device=r.device)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    g = g / g.sum()
    *lead, H, W, C = r.shape
    img = r.reshape(-1, H, W, C).permute(0, 3, 1, 2).reshape(-1, 1, H, W)
    img = torch.nn.functional.pad(img, (half, half, half, half), mode="replicate")
    img = torch.nn.functional.conv2d(img, g.reshape(1, 1, -1, 1))
    img = torch.nn.functional.conv2d(img, g.reshape(1, 1, 1, -1))
    img = img[..., k // 2::k, k // 2::k]
    h2, w2 = img.shape[-2:]
    return img.reshape(-1, C, h2, w2).permute(0, 2, 3, 1).reshape(*lead, h2, w2, C)


class LevenbergMarquardt(torch.optim.Optimizer):
    """A ``torch.optim``-style Levenberg-Marquardt optimiser for small parameter sets (poses).

    Args:
        params: the tensors to optimise (updated in place), e.g. translations and
            axis-angle rotations of objects or cameras; any shapes, float dtypes.
        damping: the initial damping lambda (relative to the diagonal of J^T J: Marquardt's
            scaling, so that parameters of different units are treated alike). The default, 1,
            starts like gradient descent: an image residual far from its minimum is not
            quadratic (Gauss-Newton steps then chase smaller silhouettes), and the damping falls
            by up to 3x per successful step (Nielsen's rule).
        robust: "l2" (default), "huber" or "geman_mcclure", applied per residual element
            (iteratively reweighted), with ``robust_scale``.
        pyramid: number of coarse-to-fine levels: the residual, which must then be an image
            (..., H, W, C), is blurred by a Gaussian of 2^k pixels and sampled every 2^k pixels
            at level k (filtering the rendered residual, not re-rendering); the solver starts at
            the coarsest level and moves to a finer one after ``steps_per_level`` steps, or
            sooner when a step fails.
        max_tries: damped solves tried per step before giving up on a step (the params stay).
        distributed: all-reduce the normal equations and objectives over the
            ``torch.distributed`` process group (each rank's residual covers its share of the
            views); default: whenever a process group is initialised.

    ``step(residual_fn)`` calls ``residual_fn(*params)`` (in the order given here; possibly
    with forward-mode dual tensors, so take them as arguments rather than closing over them)
    several times: once for the Jacobian, once per tried step. Use the same seed in all the
    calls of one step (common random numbers make the accept/reject test noise-free) and a
    new one per step. It returns the objective after the step, a float64 scalar tensor.
    """

    def __init__(self, params, damping: float = 1.0, robust: str = "l2", robust_scale: float = 0.1,
                 pyramid: int = 1, steps_per_level: int = 4, max_tries: int = 10, distributed=None,
                 min_damping: float = 0.0):
        params = list(params)
        if not params or not all(isinstance(p, torch.Tensor) for p in params):
            raise TypeError("params: expected a non-empty list of tensors")
        if not all(p.is_floating_point() for p in params):
            raise TypeError("params: expected floating tensors")
        if not (isinstance(damping, (int, float)) and damping > 0 and math.isfinite(damping)):
            raise ValueError(f"damping: expected a positive number, got {damping!r}")
        if robust not in ROBUST:
            raise ValueError(f"robust: expected one of {list(ROBUST)}, got {robust!r}")
        if not (isinstance(robust_scale, (int, float)) and robust_scale > 0):
            raise ValueError(f"robust_scale: expected a positive number, got {robust_scale!r}")
        if not (isinstance(pyramid, int) and pyramid >= 1):
            raise ValueError(f"pyramid: expected a positive integer, got {pyramid!r}")
        if not (isinstance(max_tries, int) and max_tries >= 1):
            raise ValueError(f"max_tries: expected a positive integer, got {max_tries!r}")
        super().__init__(params, dict(damping=damping))
        if not (isinstance(steps_per_level, int) and steps_per_level >= 1):
            raise ValueError(f"steps_per_level: expected a positive integer, got {steps_per_level!r}")
        self.robust, self.robust_scale, self.pyramid, self.steps_per_level = robust, robust_scale, pyramid, steps_per_level
        self.max_tries = max_tries
        self._distributed = distributed
        self.lam = float(damping)
        self.min_damping = float(min_damping)
        self.nu = 2.0
        self.level = pyramid - 1
        self._at_level = 0
        self.history = []  # per step: dict(objective, lam, level, accepted, tries)

    @property
    def tensors(self) -> list:
        return [p for g in self.param_groups for p in g["params"]]

    def _reduce(self, *xs):
        dist = torch.distributed
        on = self._distributed if self._distributed is not None else (dist.is_available() and dist.is_initialized())
        if not on:
            return xs
        out = []
        for x in xs:
            x = x.clone()
            dist.all_reduce(x)
            out.append(x)
        return out

    def _damp_more(self) -> bool:
        """Nielsen's increase after a rejected try, bounded: False once the damping is at
        MAX_DAMPING, where a step is below float64's resolution of the params (more tries would
        only render again; unbounded, the damping overflowed to inf after ~45 rejected tries and
        the next step was NaN)."""
        if self.lam >= MAX_DAMPING:
            return False
        self.lam = min(self.lam * self.nu, MAX_DAMPING)
        self.nu = min(self.nu * 2, MAX_DAMPING)
        return True

    def _residual(self, fn, values):
        r = fn(*values)
        if not isinstance(r, torch.Tensor):
            raise TypeError(f"residual_fn: expected a tensor, got {type(r).__name__}")
        if self.pyramid > 1:
            if r.dim() < 3:
                raise ValueError("residual_fn: with pyramid > 1 the residual must be an image (..., H, W, C)")
            r = _pool(r, self.level)
        return r.reshape(-1).to(F64)

    @torch.no_grad()
    def step(self, residual_fn):
        ps = self.tensors
        shapes = [p.shape for p in ps]
        sizes = [p.numel() for p in ps]
        x0 = torch.cat([p.detach().reshape(-1).to(F64) for p in ps])

        def unflat(x):
            parts = torch.split(x, sizes)
            return [part.reshape(s).to(p.dtype) for part, s, p in zip(parts, shapes, ps)]

        def f(x):
            return self._residual(residual_fn, unflat(x))

        def with_value(x):
            r = f(x)
            return r, r  # the residual itself comes back as the aux output: one render for both

        with torch.enable_grad():
            J, r = torch.func.jacfwd(with_value, has_aux=True)(x0)
        J, r = J.to(F64), r.to(F64)
        w = _robust_weights(r, self.robust, self.robust_scale)
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        F0 = _robust_loss(r, self.robust, self.robust_scale)
        A, g, F0 = self._reduce(A, g, F0)
        diag = torch.diagonal(A).clamp_min(1e-12 * float(torch.diagonal(A).max().clamp_min(1e-300)))
        accepted, tries, F = False, 0, F0
        for tries in range(1, self.max_tries + 1):
            M = A + self.lam * torch.diag(diag)
            try:
                v = -torch.linalg.solve(M, g)
            except RuntimeError:  # singular even with damping: damp more
                if not self._damp_more():
                    break
                continue
            delta = v
            predicted = -(delta @ g) - 0.5 * (delta @ (A @ delta))
            F_new = _robust_loss(f(x0 + delta), self.robust, self.robust_scale)
            (F_new,) = self._reduce(F_new)
            rho = float((F0 - F_new) / predicted) if float(predicted) > 0 else -1.0
            if math.isfinite(float(F_new)) and rho > 0:
                for p, val in zip(ps, unflat(x0 + delta)):
                    p.copy_(val)
                self.lam = max(self.min_damping, self.lam * max(1 / 3, 1 - (2 * rho - 1) ** 3))  # Nielsen's update
                self.nu = 2.0
                accepted, F = True, F_new
                break
            if not self._damp_more():
                break
        # A finer level once this one has had its steps. (The model's predicted gain cannot tell
        # convergence: the Jacobian and the residual share their samples, so their noise correlates.)
        self._at_level += 1
        if self.level > 0 and (not accepted or self._at_level >= self.steps_per_level):
            self.level -= 1
            self._at_level = 0
        self.history.append(dict(objective=float(F), lam=self.lam, level=self.level, accepted=accepted, tries=tries))
        return F.detach()
