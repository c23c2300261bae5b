"""The camera `camera.driver` names, connected: the RealSense D415, or the simulated one in the simulated cell.

Callers get the camera contract (`harvestd.drivers.camera.Camera`) and nothing else, so the code that uses a
camera is the same on the harvester and in simulation.
"""

from __future__ import annotations

from harvestd.config import Config
from harvestd.drivers.camera import Camera


def open_camera(config: Config) -> Camera:
    """Open and connect the configured camera (`CameraNotConnectedError` when it cannot be)."""
    camera: Camera
    if config.camera.driver == "realsense":
        from harvestd.drivers.realsense import RealSenseCamera

        camera = RealSenseCamera(config.camera)
    else:
        from sim_drivers.cell_camera import SimulatedCellCamera

        camera = SimulatedCellCamera(config)
    camera.connect()
    return camera
