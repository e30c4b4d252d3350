"""The simulated Elephant Trunk and its fixed camera (ROS-free cores)."""

from .camera import marker_pattern, PlateView, RenderResult, TrunkCamera

__all__ = ['marker_pattern', 'PlateView', 'RenderResult', 'TrunkCamera']
