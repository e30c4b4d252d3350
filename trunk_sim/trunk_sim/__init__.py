"""The simulated Elephant Trunk and its fixed cameras (ROS-free cores)."""

from .camera import (CameraRig, make_scene, marker_grid, one_camera, PlateView,
                     RenderResult, Scene, Spheres, TrunkCamera)
from .robot import Clip, StepResult, TrunkRobot

__all__ = ['CameraRig', 'Clip', 'make_scene', 'marker_grid', 'one_camera', 'PlateView',
           'RenderResult', 'Scene', 'Spheres', 'StepResult', 'TrunkCamera', 'TrunkRobot']
