"""The differentiable ops of a fast backend, each built once from its forward and backward kernels.

A backend supplies ``forward(*args) -> outputs`` (a tuple of tensors) and
``backward(*args, *output_grads) -> (grad of args[0], grad of args[1])``; :func:`differentiable`
wraps them in a ``torch.autograd.Function`` (differentiable w.r.t. the first two arguments) and
the dispatch entry point, so every backend and op treats gradients, missing output gradients
(zeros of the output's shape) and other inputs that require grad (a clear error) the same way.

- ``composite``: ``forward(alpha, values, H, out_hw) -> (image, opacity)``,
  ``backward(alpha, values, H, out_hw, g_image, g_opacity) -> (g_alpha, g_values)``
  (:func:`differentiable_composite`).
- ``grid_composite``: ``forward(density, values, lo, hi, origins, directions, near, far, step,
  occupancy) -> (image, opacity)``, ``backward(*args, g_image, g_opacity, image, opacity) ->
  (g_density, g_values)``: with ``saves_outputs`` the backward also takes the forward's outputs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

Forward = Callable[..., tuple[torch.Tensor, ...]]
Backward = Callable[..., tuple[torch.Tensor, torch.Tensor]]


def differentiable(backend: str, op: str, names: Sequence[str], init: Callable[[torch.device], object],
                   forward: Forward, backward: Backward, saves_outputs: bool = False
                   ) -> tuple[type[torch.autograd.Function], Callable]:
    """``(Function, op)`` for a backend's op; assign both at module level.

    ``names`` names every argument of ``forward`` (for the error when one that is not
    differentiable requires grad); the first two are the differentiable ones. With
    ``saves_outputs`` the forward's outputs are kept for the backward, which takes them after the
    output gradients (autograd then refuses an in-place change to them before the backward).
    """
    wrt = tuple(names[:2])

    class Function(torch.autograd.Function):
        @staticmethod
        def forward(ctx, *args):
            ctx.is_tensor = [isinstance(a, torch.Tensor) for a in args]
            ctx.others = [None if t else a for a, t in zip(args, ctx.is_tensor, strict=True)]
            # Kernels get detached views: frameworks that inspect .grad (Taichi) must not see autograd leaves.
            outputs = forward(*_detached(args))
            ctx.output_shapes = [o.shape for o in outputs]
            ctx.save_for_backward(*(a for a in args if isinstance(a, torch.Tensor)),
                                  *(outputs if saves_outputs else ()))
            return outputs

        @staticmethod
        def backward(ctx, *grads):
            saved = iter(ctx.saved_tensors)
            args = [next(saved) if t else a for a, t in zip(ctx.others, ctx.is_tensor, strict=True)]
            outputs = list(saved)  # the forward's outputs with saves_outputs, else none
            like = args[0]
            grads = [like.new_zeros(s) if g is None else g.contiguous()
                     for g, s in zip(grads, ctx.output_shapes, strict=True)]
            g_first, g_second = backward(*_detached(args), *grads, *_detached(outputs))
            return (g_first, g_second, *([None] * (len(args) - 2)))

    Function.__name__ = Function.__qualname__ = f"{backend.capitalize()}{_camel(op)}Function"
    Function.__doc__ = f"{op} with a {backend} backward kernel; differentiable w.r.t. {' and '.join(wrt)}."

    def apply(*args):
        init(args[0].device)
        grad = torch.is_grad_enabled()
        for name, a in zip(names[2:], args[2:], strict=True):
            if grad and isinstance(a, torch.Tensor) and a.requires_grad:
                raise ValueError(
                    f"the {backend} {op} is differentiable w.r.t. {' and '.join(wrt)} only; "
                    f"{name} requires grad (detach it, or use backend='torch')"
                )
        if grad and (args[0].requires_grad or args[1].requires_grad):
            return Function.apply(*args)
        return forward(*args)

    return Function, apply


def differentiable_composite(backend: str, init: Callable[[torch.device], object], forward: Forward,
                             backward: Backward) -> tuple[type[torch.autograd.Function], Callable]:
    """``(Function, composite)`` for a backend's MPI composite; assign both at module level."""
    Function, apply = differentiable(backend, "composite", ("alpha", "values", "H_mpi_from_cam", "out_hw"), init,
                                     forward, backward)

    def composite(alpha: torch.Tensor, values: torch.Tensor, H_mpi_from_cam: torch.Tensor | None, out_hw):
        return apply(alpha, values, H_mpi_from_cam, tuple(out_hw))

    return Function, composite


def _detached(args):
    return [a.detach() if isinstance(a, torch.Tensor) else a for a in args]


def _camel(op: str) -> str:
    return "".join(part.capitalize() for part in op.split("_"))
