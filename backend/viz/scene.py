"""The stage in 3D: base with its V-groove, table, PZT block, VCM body and shaft, sensor probe and
the target marker, moving live with the stage and coloured by mode.

The table's displacement is magnified (shown in the scene's label) so that micrometres are
visible on a part 130 mm long. viser listens on loopback only; the scene is updated at up to
15 Hz, and only when what it shows changes, from the control loop's latest snapshot by a thread of
its own, in one atomic batch per frame.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
from collections.abc import Sequence
from typing import Any

import viser

from backend.records import Mode
from backend.runtime.axis import Axis

MAGNIFICATION = 100.0  # scene mm per stage mm
FRAME_S = 1.0 / 15.0
STEP_UM = 0.5  # 0.05 mm in the scene: well under a pixel
MODE_COLOURS = {
    Mode.IDLE: (150, 150, 150),
    Mode.ROUGH: (70, 130, 220),
    Mode.PRECISION: (240, 160, 40),
    Mode.HOLDING: (60, 180, 90),
    Mode.JOGGING: (120, 90, 220),
    Mode.STOPPING: (200, 200, 60),
    Mode.FAULT: (220, 50, 50),
    Mode.ESTOP: (220, 0, 0),
    Mode.COMMISSIONING: (200, 120, 200),
}
M = 1e-3  # scene units are metres; dimensions below in mm


ROW_M = 90 * M  # stages side by side, one row each


class _StageView:
    """One stage's parts in the scene, under /{axis}/, in its own row."""

    def __init__(self, scene: Any, axis: Axis, row: int) -> None:
        self.axis = axis
        self.y = -row * ROW_M
        y = self.y
        root = f"/{axis.name}"
        scene.add_box(
            f"{root}/base",
            color=(90, 90, 100),
            dimensions=(260 * M, 60 * M, 20 * M),
            position=(60 * M, y, -10 * M),
        )
        scene.add_box(
            f"{root}/groove",
            color=(60, 60, 70),
            dimensions=(200 * M, 12 * M, 2 * M),
            position=(60 * M, y, 1 * M),
        )
        scene.add_box(
            f"{root}/vcm",
            color=(40, 40, 40),
            dimensions=(50 * M, 40 * M, 40 * M),
            position=(-60 * M, y, 20 * M),
        )
        self.shaft = scene.add_box(
            f"{root}/shaft",
            color=(180, 180, 190),
            dimensions=(40 * M, 8 * M, 8 * M),
            position=(-25 * M, y, 20 * M),
        )
        self.pzt = scene.add_box(
            f"{root}/pzt",
            color=(200, 120, 60),
            dimensions=(20 * M, 12 * M, 12 * M),
            position=(5 * M, y, 20 * M),
        )
        self.table = scene.add_box(
            f"{root}/table",
            color=MODE_COLOURS[Mode.IDLE],
            dimensions=(130 * M, 35 * M, 25 * M),
            position=(80 * M, y, 12.5 * M),
        )
        scene.add_box(
            f"{root}/probe",
            color=(220, 220, 230),
            dimensions=(10 * M, 10 * M, 30 * M),
            position=(160 * M, y, 20 * M),
        )
        self.target = scene.add_box(
            f"{root}/target",
            color=(255, 0, 255),
            dimensions=(1 * M, 40 * M, 1 * M),
            position=(145 * M, y, 26 * M),
            visible=False,
        )
        self.label = scene.add_label(
            f"{root}/label",
            f"{axis.name}: displacement x{MAGNIFICATION:g}",
            position=(60 * M, y - 40 * M, 40 * M),
        )
        self.last_mode, self.last_x_um, self.last_target_um = "", math.inf, math.inf

    def update(self, server: viser.ViserServer) -> None:
        """Send what changed by more than a fraction of a pixel (STEP_UM of stage travel), or
        the mode, so that a stage at rest costs the browser nothing."""
        s = self.axis.state()
        x_um = 0.0 if math.isnan(s.position_m) else s.position_m * 1e6
        target_um = s.target_m * 1e6
        moved = abs(x_um - self.last_x_um) >= STEP_UM
        retargeted = not math.isnan(target_um) and abs(target_um - self.last_target_um) >= STEP_UM
        if not (moved or retargeted or s.mode != self.last_mode):
            return
        y = self.y
        with server.atomic():
            if moved:
                x = x_um * 1e-6 * MAGNIFICATION
                self.table.position = (80 * M + x, y, 12.5 * M)
                self.pzt.position = (5 * M + x, y, 20 * M)
                self.shaft.position = (-25 * M + x, y, 20 * M)
                self.last_x_um = x_um
            if retargeted:
                self.target.visible = True
                self.target.position = (145 * M + target_um * 1e-6 * MAGNIFICATION, y, 26 * M)
                self.last_target_um = target_um
            if s.mode != self.last_mode:
                self.table.color = MODE_COLOURS[s.mode]
                self.label.text = f"{self.axis.name}: {s.mode} - displacement x{MAGNIFICATION:g}"
                self.last_mode = s.mode


class StageScene:
    """Every axis's stage, each where it is."""

    def __init__(self, axes: Sequence[Axis], host: str = "127.0.0.1", port: int = 0) -> None:
        # viser prints a banner with its own address whatever `verbose` says; operators must use
        # the console's address (viser is reached through the API's /viser/ proxy), so hide it.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(
                host=host, port=port, label="piezo-vcm stage", verbose=False
            )
        middle_y = -(len(axes) - 1) * ROW_M / 2
        camera = self.server.initial_camera
        camera.position = (0.04, middle_y - 0.19 * (1 + 0.5 * (len(axes) - 1)), 0.11 * len(axes))
        camera.look_at = (0.03, middle_y, 0.01)
        camera.up = (0.0, 0.0, 1.0)
        # The scene displays; it commands nothing. Its (empty) control panel starts minimised so
        # the stage fills the console's frame.
        self.server.gui.configure_theme(show_logo=False, show_share_button=False)
        panel = self.server.gui.main_panel
        panel.dock_right()
        panel.minimize()
        self.stages = [_StageView(self.server.scene, axis, row) for row, axis in enumerate(axes)]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="viser-scene", daemon=True)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.server.stop()

    def _run(self) -> None:
        # The browser renders on demand: every update costs a frame.
        while not self._stop.wait(FRAME_S):
            for stage in self.stages:
                stage.update(self.server)
