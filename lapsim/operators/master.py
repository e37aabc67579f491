"""The operator side: where the hand that drives each instrument is.

- On the robotic laparoscopic trainer the operator holds the instrument itself: the hand is at the
  handle, on the shaft axis outside the fulcrum, a fixed instrument length behind the tip
  (``TrainerHandles``). There is no clutch.
- On the da Vinci the operator holds a master manipulator; the tool follows its motion scaled down
  (3:1 by default, the da Vinci's usual "fine" scaling). When the hand nears the edge of the master's
  workspace the operator clutches: the tool stays, the hand moves back toward the centre, the clutch
  flag is up meanwhile (``MasterConsole``). While the robot moves the tool automatically
  (human-machine collaboration) the hand does not follow it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrainerHandles:
    """The hand pose at the trainer's handle: ``instrument_length`` (m) behind the tip on the shaft axis."""

    instrument_length: float = 0.36

    def reset(self, tip_pos: np.ndarray, tip_quat: np.ndarray, shaft_dir: np.ndarray) -> None:
        pass

    def update(self, tip_pos: np.ndarray, tip_quat: np.ndarray, shaft_dir: np.ndarray, dt: float,
               automatic: bool = False) -> tuple[np.ndarray, np.ndarray, bool]:
        return tip_pos - self.instrument_length * shaft_dir, tip_quat, False


@dataclass
class MasterConsole:
    """A master manipulator driving one tool with motion scaling and clutching.

    ``scale``: master displacement per tool displacement (3 = the hand moves 3 mm per tool mm).
    ``workspace_radius``: beyond this distance from the master's centre the operator clutches and
    brings the hand back toward the centre at ``clutch_speed`` (m/s).
    """

    scale: float = 3.0
    workspace_radius: float = 0.12
    recentre_to: float = 0.03
    clutch_speed: float = 0.25

    def reset(self, tip_pos: np.ndarray, tip_quat: np.ndarray, shaft_dir: np.ndarray) -> None:
        self._offset = -self.scale * np.asarray(tip_pos, dtype=float)  # master = offset + scale * tip
        self._hand = np.zeros(3)
        self._last_tip = np.asarray(tip_pos, dtype=float).copy()
        self._clutching = False

    def update(self, tip_pos: np.ndarray, tip_quat: np.ndarray, shaft_dir: np.ndarray, dt: float,
               automatic: bool = False) -> tuple[np.ndarray, np.ndarray, bool]:
        tip_pos = np.asarray(tip_pos, dtype=float)
        if automatic:
            # the robot moves the tool; the hand stays where it is
            self._offset = self._hand - self.scale * tip_pos
        if self._clutching:
            # the tool is held still while the hand travels back toward the centre
            r = np.linalg.norm(self._hand)
            step = self.clutch_speed * dt
            if r <= self.recentre_to + step:
                self._clutching = False
            else:
                self._hand = self._hand * (1 - step / r)
            self._offset = self._hand - self.scale * tip_pos
        else:
            self._hand = self._offset + self.scale * tip_pos
            if np.linalg.norm(self._hand) > self.workspace_radius and not automatic:
                self._clutching = True
        self._last_tip = tip_pos.copy()
        return self._hand.copy(), np.asarray(tip_quat, dtype=float).copy(), bool(self._clutching)
