"""The simulated Elephant Trunk and its fixed camera (ROS-free cores)."""

from .camera import marker_pattern, PlateView, RenderResult, TrunkCamera
from .robot import Clip, StepResult, TrunkRobot

__all__ = ['Clip', 'marker_pattern', 'PlateView', 'RenderResult', 'StepResult', 'TrunkCamera',
           'TrunkRobot']
