"""Real vehicles over MAVLink: link, safety layer, cameras, a simulated vehicle, and MAVLinkVecEnv.

Modules, one job each: :mod:`.transport` (URIs, MAVLink 2 connections, signing keys), :mod:`.modes`
(PX4 / ArduPilot mode numbers), :mod:`.geometry` (body-frame segments -> LOCAL_NED targets),
:mod:`.link` (one I/O thread per vehicle), :mod:`.safety` (limits, clamps, fence guard),
:mod:`.supervisor` (monitoring and escalating responses), :mod:`.camera`, :mod:`.flight_log`,
:mod:`.vec_env` (:class:`MAVLinkVecEnv`), :mod:`.vehicle_sim` (a simulated vehicle following PX4's and
ArduPilot's documented behaviour), :mod:`.offline` (segments flown in simulated time).
"""

from sb3_worldvln.envs.mavlink.camera import CameraError, OpenCVCamera, SimulatedCamera
from sb3_worldvln.envs.mavlink.link import CommandError, LinkConfig, MAVLinkLink, VehicleState
from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig
from sb3_worldvln.envs.mavlink.supervisor import SafetySupervisor
from sb3_worldvln.envs.mavlink.transport import MAVLinkURIError
from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, MAVLinkVecEnv, OperatorRequired, VehicleParked
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicle, SimVehicleConfig

__all__ = ["CameraError", "CommandError", "Geofence", "LinkConfig", "MAVLinkEnvConfig", "MAVLinkLink",
           "MAVLinkURIError", "MAVLinkVecEnv", "OpenCVCamera", "OperatorRequired", "SafetyConfig",
           "SafetySupervisor", "SimVehicle", "SimVehicleConfig", "SimulatedCamera", "VehicleParked",
           "VehicleState"]
