"""End-to-end with MAVSDK (the native C++ core through its Python binding, mavsdk 4.x): the
client robotics engineers use against PX4 must take `sitl` for PX4 and fly it."""

import time

from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry

from conftest import wall


def wait_until(what, condition, sim_s):
    deadline = time.monotonic() + wall(sim_s)
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_mavsdk_connects_arms_takes_off_flies_offboard_and_lands(start_sitl):
    s = start_sitl("--scenario", "a", connect=False)
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(mavsdk.add_any_connection(f"udpin://0.0.0.0:{14540 + s.instance}")) == 0
        system = mavsdk.first_autopilot(wall(5))
        assert system is not None, "MAVSDK found no autopilot"
        assert system.get_system_id() == 1
        assert system.autopilot_type() == Autopilot.PX4
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)
        wait_until("health_all_ok (sensors, local position, home)", telemetry.health_all_ok, 10)
        assert telemetry.flight_mode() == FlightMode.HOLD
        # UNKNOWN until MAVSDK's first EXTENDED_SYS_STATE, which may come after the health.
        wait_until("landed state on the ground",
                   lambda: telemetry.landed_state() == LandedState.ON_GROUND, 2)

        action.set_takeoff_altitude(3.5)  # MIS_TAKEOFF_ALT over the param protocol
        action.arm()
        action.takeoff()
        wait_until("3.5 m", lambda: abs(telemetry.position().relative_altitude_m - 3.5) < 0.15, 15)
        wait_until("Hold after takeoff", lambda: telemetry.flight_mode() == FlightMode.HOLD, 5)
        assert telemetry.in_air()

        offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        offboard.start()  # MAVSDK streams the setpoint and switches to OFFBOARD
        wait_until("OFFBOARD", lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 3)
        wait_until("1 m/s north", lambda: abs(telemetry.velocity_ned().north_m_s - 1.0) < 0.1, 6)
        offboard.stop()  # back to Hold
        wait_until("Hold after offboard", lambda: telemetry.flight_mode() == FlightMode.HOLD, 3)

        action.land()
        wait_until("LAND", lambda: telemetry.flight_mode() == FlightMode.LAND, 3)
        wait_until("on the ground", lambda: telemetry.landed_state() == LandedState.ON_GROUND, 15)
        wait_until("auto-disarm", lambda: not telemetry.armed(), 5)
    finally:
        mavsdk.destroy()
