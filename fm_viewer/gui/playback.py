"""Playback folder: frame slider, step buttons, play / pause, speed, base rate, loop."""

from __future__ import annotations

import contextlib
from typing import Any

import viser

from ..state import Playback, assign
from . import Controller


class PlaybackFolder:
    def __init__(self, gui: Any, app: Controller, fps: float) -> None:
        with gui.add_folder("Playback"):
            self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.frame.on_update(lambda _: app.set_frame(int(self.frame.value)))

            self.step = gui.add_button_group("Step", ("-10", "-1", "+1", "+10"))
            self.step.on_click(lambda _: app.step(int(self.step.value)))

            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.play.on_click(lambda _: app.toggle_play())

            self.speed = gui.add_slider("Speed", min=0.25, max=4.0, step=0.25, initial_value=1.0,
                                        hint="multiplier of the base frame rate")
            self.speed.on_update(lambda _: app.update_state(
                lambda s: assign(s.playback, speed=float(self.speed.value))))

            self.fps = gui.add_number("Base fps", initial_value=float(fps), min=1.0, max=60.0, step=1.0)
            self.fps.on_update(lambda _: app.update_state(
                lambda s: assign(s.playback, base_fps=float(self.fps.value))))

            self.loop = gui.add_checkbox("Loop", initial_value=True)
            self.loop.on_update(lambda _: app.update_state(
                lambda s: assign(s.playback, loop=bool(self.loop.value))))

    def playback(self, num_frames: int) -> Playback:
        """A fresh :class:`Playback` of ``num_frames`` frames with the folder's settings."""
        return Playback(num_frames=num_frames, base_fps=float(self.fps.value), loop=bool(self.loop.value),
                        speed=float(self.speed.value))

    def reset(self, num_frames: int) -> None:
        """A newly opened sequence: the slider spans its frames and stands at 0."""
        self.frame.max = max(1, num_frames - 1)
        self.frame.disabled = num_frames < 2
        with contextlib.suppress(Exception):
            self.frame.value = 0

    def show_playing(self, playing: bool) -> None:
        self.play.label = "Pause" if playing else "Play"
        self.play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
