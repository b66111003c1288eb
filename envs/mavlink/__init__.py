"""Real vehicles over MAVLink: link, safety layer, cameras, a simulated vehicle, and MAVLinkVecEnv.

Modules, one job each: :mod:`.transport` (URIs, MAVLink 2 connections, signing keys), :mod:`.modes`
(PX4 / ArduPilot mode numbers), :mod:`.geometry` (body-frame segments -> LOCAL_NED targets),
:mod:`.link` (one I/O thread per vehicle), :mod:`.vehicle_sim` (a PX4-style simulated vehicle).
"""

from sb3_worldvln.envs.mavlink.link import CommandError, LinkConfig, MAVLinkLink, VehicleState
from sb3_worldvln.envs.mavlink.transport import MAVLinkURIError
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

__all__ = ["CommandError", "LinkConfig", "MAVLinkLink", "MAVLinkURIError", "SimVehicle", "SimVehicleConfig",
           "VehicleState"]
