"""LiberoConfig: how the LIBERO suite renders, acts and parallelizes (frozen, validated)."""

from __future__ import annotations

from dataclasses import dataclass

ACTION_REPRS = ("delta", "absolute")


@dataclass(frozen=True)
class LiberoConfig:
    """image_size: both cameras, square (64 for the tiny generalist, 224 for pi0.5).
    action_repr: "delta" = LIBERO's OSC_POSE action (position / 0.05 m, rotation / 0.5 rad,
    gripper > 0 closes); "absolute" = the same with the position part replaced by the target
    end-effector position in metres (the env converts it back, clipped to one step).
    max_steps: per-episode horizon (None: the scene's own, 300).
    workers: simulator processes (episodes are spread over them round-robin).
    render_all_cameras: render the third-person camera in wrist-only tasks too (for `suite show`);
    the policy still does not get it (image_masks False)."""

    image_size: int = 64
    action_repr: str = "delta"
    max_steps: int | None = None
    workers: int = 2
    render_all_cameras: bool = False
    fast_render: bool = True

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 512:
            raise ValueError(f"image_size must be in [16, 512], got {self.image_size}")
        if self.action_repr not in ACTION_REPRS:
            raise ValueError(f"action_repr must be one of {ACTION_REPRS}, got {self.action_repr!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if not 1 <= self.workers <= 64:
            raise ValueError(f"workers must be in [1, 64], got {self.workers}")
