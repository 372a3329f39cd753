"""Turning a validated config into the simulated parts' inputs."""

from __future__ import annotations

from haptic.config import Config, ConfigError
from sim_device.closed_loop import Scenario


def offline_scenario(cfg: Config, need_pilot: bool = True) -> Scenario:
    """The closed-loop scenario of ``haptic simulate``: the pilot's command as ``v_ref`` rows.

    ``hand_target`` rows map to ``v_ref = target / k_s`` (SPEC §5); a ``hand_force`` script
    needs the joystick's dynamics and is refused (run it with ``haptic sim``).
    """
    op = cfg.operator
    if op.hand_force is not None and need_pilot:
        raise ConfigError(
            f"{cfg.source}: [operator] hand_force needs the simulated joystick; "
            "haptic simulate takes v_ref or hand_target (use haptic sim)"
        )
    if op.hand_force is not None:
        rows: tuple = ()
    elif op.hand_target is not None:
        k_s = cfg.haptic.k_s
        rows = tuple(tuple([r[0], *(v / k_s for v in r[1:])]) for r in op.hand_target)
    else:
        rows = tuple(tuple(r) for r in (op.v_ref or ()))
    sc = cfg.scenario
    return Scenario(
        name=sc.name,
        duration_s=sc.duration,
        dt_s=sc.dt,
        dims=sc.dims,
        ebsm=cfg.ebsm,
        scanner=cfg.scanner,
        vehicle=cfg.vehicle,
        world=cfg.world,
        v_ref_rows=rows,
    )


def vehicle_scenario(cfg: Config) -> Scenario:
    """The scenario of a simulated vehicle (``haptic vehicle-sim``): its world, vehicle and
    scanner; the pilot is the master's (any ``[operator]`` script is fine here)."""
    return offline_scenario(cfg, need_pilot=False)
