"""The arms that execute SlideCommands, behind one interface.

A driver executes one `SlideCommand` at a time and returns the action's `ContactEvents`; it may
stream every raw sample (`DriverContext.on_sample`) for a contact detector in another process.
Drivers are found by name in `DRIVERS`: an entry names its module and factory, loaded on first
use, so that choosing a driver imports only its own dependencies (MuJoCo, a robot's SDK).

A new driver is its own module with a `make(ctx: DriverContext) -> TouchDriver` and one line in
`DRIVERS`; nothing else changes (the CLI's `--driver` choices, the run spec, the driver and
contact services read this table)."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from ..config import CalibrationConfig
from ..types import ContactEvents, RobotState, SlideCommand

if TYPE_CHECKING:  # the table below is read by command lines that need no mesh or robot library
    from ..environment import Environment
    from ..robot import RobotModel

__all__ = ["DRIVERS", "DriverContext", "DriverInfo", "TouchDriver", "driver_info", "make_driver"]


class TouchDriver(Protocol):
    """An arm that touches and slides. `execute` runs one command to its end (the arm back home,
    or waiting at the action's start for a next command that may hop from there) and returns its
    events; `go_home` brings a waiting arm home; `stats` adds run statistics to result.json
    (forces in N, times in s); `close` brings the arm home and releases it."""

    def execute(self, cmd: SlideCommand) -> ContactEvents: ...

    def go_home(self) -> None: ...

    def stats(self) -> dict: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class DriverContext:
    """What a driver is built from. T_world_base_true: (7,) where a simulated arm's base is (a
    real arm has none). on_sample(state, phase): every raw sample, for a driver that streams
    them. should_stop(): true once the action under way must be cut short (shutdown). robot_ip:
    a real arm's address; dry_run: it connects and checks the arm but refuses every action."""

    robot: RobotModel
    env: Environment
    config: CalibrationConfig
    seed: int = 0
    T_world_base_true: np.ndarray | None = None
    on_sample: Callable[[RobotState, str], None] | None = None
    should_stop: Callable[[], bool] | None = None
    render_dir: str | None = None
    robot_ip: str | None = None
    dry_run: bool = False  # a real arm: connect and check it, plan, never move


@dataclass(frozen=True)
class DriverInfo:
    """A registry entry. target: "module:factory", imported on first use. streams_samples: its
    observations come from the contact detector over the raw stream (else it detects contact
    itself and its events are the observation). simulated: it knows the true base pose."""

    name: str
    target: str
    streams_samples: bool
    simulated: bool
    description: str
    contact_source: str = "wrench"  # contact.source unless the user sets it: what the arm senses with
    parks: bool = False  # its arm waits at an action's start (`TouchSlideSkill.parks`): the planner plans hops

    def factory(self) -> Callable[[DriverContext], TouchDriver]:
        module, _, name = self.target.partition(":")
        return getattr(importlib.import_module(module), name)


DRIVERS = {d.name: d for d in (
    DriverInfo("kinematic", "selfcal_core.drivers.kinematic:make", False, True,
               "the exact kinematic touch simulator (no physics)"),
    DriverInfo("mujoco", "selfcal_core.drivers.mujoco:make", True, True,
               "MuJoCo physics: impedance control, wrist force/torque sensor, contact detector", parks=True),
    DriverInfo("franka", "selfcal_core.drivers.franka:make", True, False,
               "a Franka FR3 or Panda through franky (--robot-ip; contact from its external-torque estimate)",
               "external_torque", parks=True),
)}


def driver_info(name: str) -> DriverInfo:
    if name not in DRIVERS:
        raise ValueError(f"driver {name!r}: expected one of {', '.join(DRIVERS)}")
    return DRIVERS[name]


def make_driver(name: str, ctx: DriverContext) -> TouchDriver:
    info = driver_info(name)
    if info.simulated and ctx.T_world_base_true is None:
        raise ValueError(f"driver {name!r} simulates the arm: it needs the true base pose")
    return info.factory()(ctx)
