"""Machine-vision camera: the protocol every backend implements, and the backends."""

from drivers.camera.base import Camera, CameraInfo, CameraSettings, Frame, Roi

__all__ = ["Camera", "CameraInfo", "CameraSettings", "Frame", "Roi"]
