"""Step-length smoothing: a motion prior on the model's weakest output.

The model's rotation and translation direction are good frame by frame; its
step *length* is not (docs/training_log.md: a per-frame log
error of 0.1-0.45 whose lag-1 autocorrelation is 0.5-0.9 on the simulator's
streets). A camera on a robot or a car does not change its speed by tens of
percent in a fifteenth of a second, so ``run`` keeps a first-order filter on
the log *speed* (step length over the frame interval):

    s <- s + g * clip(log(L / dt) - s, -clip_log, clip_log),   g = 1 - exp(-dt / tau_s)

and replaces each step's length by ``exp(s) * dt``, keeping its direction and
rotation. Working in speed and seconds makes it rate-free: a dropped frame
(twice the interval, twice the step) is no innovation at all, and ``tau_s``
means the same at 15 and at 30 fps. ``clip_log`` bounds what one frame can
do (a glitch moves the speed by at most ``g * clip_log``). Without
timestamps the frames are taken to come at ``fps``.

A still camera is not the filter's business: the track refinement's parallax
check (``tracks.TrackConfig``) shrinks the step *after* it (the filter sees
the length before that factor), so a stop shows at once and the speed it had
is what the filter remembers when the camera moves on.

A gain on every length (``rescale``, off unless the window's scale is on:
``tracks.TrackConfig.window_scale_tau_s``): the model's step length is a
prior near its training speeds, off by a factor on footage unlike them
(real handheld steps 4x too long); where the depth triangulated over the
model's window measures that factor, the gain takes it out. It is a bias of
the model, kept apart from the filtered speed.

The price is lag: after a real change of speed the length follows with the
time constant ``tau_s``. ``tau_s`` was chosen on validation sequences; what
it does on held-out, recorded and varied-speed motion is in the model card.
Pure Python; O(1) state.
"""

from __future__ import annotations

import math

DEFAULT_TAU_S: float | None = 1.0  # run's default (s), chosen on validation (docs/training_log.md)
MIN_LEN = 1e-6  # a step shorter than this counts as this (log of zero)


class StepLengthFilter:
    """``tau_s``: time constant (s), > 0. ``clip_log``: largest innovation
    one frame may bring (natural log). ``fps``: the frame rate assumed when a
    frame has no timestamp."""

    def __init__(self, tau_s: float, clip_log: float = 1.0, fps: float = 15.0):
        if not (tau_s > 0 and math.isfinite(tau_s)):
            raise ValueError(f"{tau_s=} must be a positive number of seconds (0 / None: no filter)")
        if not clip_log > 0:
            raise ValueError(f"{clip_log=} must be > 0")
        if not fps > 0:
            raise ValueError(f"{fps=} must be > 0")
        self.tau_s, self.clip_log, self.fps = float(tau_s), float(clip_log), float(fps)
        self.log_speed: float | None = None
        self.log_gain, self.gain_measured = 0.0, False

    def reset(self) -> None:
        self.log_speed = None
        self.log_gain, self.gain_measured = 0.0, False

    def rescale(self, ratio: float, dt: float | None, tau_s: float, log_gain_then: float) -> None:
        """A measurement that the lengths given out lately, at the gain
        ``exp(log_gain_then)``, were ``ratio`` times too long: the gain on
        every length from now on moves towards ``exp(log_gain_then) / ratio``
        with the time constant ``tau_s`` (the first measurement sets it; at
        most ``clip_log`` a frame after that). A bias the model's step
        carries, not its speed: the filter's speed stays the model's."""
        if not (ratio > 0 and math.isfinite(ratio)):
            return
        if dt is None or not (dt > 0 and math.isfinite(dt)):
            dt = 1.0 / self.fps
        target = log_gain_then - math.log(ratio)
        if not self.gain_measured:
            self.log_gain, self.gain_measured = target, True
            return
        g = 1.0 - math.exp(-dt / tau_s)
        self.log_gain += g * min(max(target - self.log_gain, -self.clip_log), self.clip_log)

    def update(self, length: float, dt: float | None) -> float:
        """One step of ``length`` over ``dt`` seconds (None: ``1 / fps``) ->
        the filtered length over the same interval."""
        if dt is None or not (dt > 0 and math.isfinite(dt)):
            dt = 1.0 / self.fps
        z = math.log(max(float(length), MIN_LEN) / dt)
        if self.log_speed is None:
            self.log_speed = z
        else:
            g = 1.0 - math.exp(-dt / self.tau_s)
            self.log_speed += g * min(max(z - self.log_speed, -self.clip_log), self.clip_log)
        return math.exp(self.log_speed + self.log_gain) * dt
