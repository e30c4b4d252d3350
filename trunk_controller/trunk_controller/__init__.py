"""Setpoint regulation of a continuum robot's tip with null-space subtasks (paper Sec. 4)."""

from .controller import (clearance_penalty, clearances, CONTROLLER_PARAMETERS, ControllerConfig,
                         ControllerOutput, ControllerStatus,
                         filtered_pseudoinverse, goal_from_pose, GoalStatus, obstacle_array,
                         SetpointController, SUBTASK_MODES, task_error, wrap_angle)
from .kernels import warm_up

__all__ = [
    'clearance_penalty', 'clearances', 'CONTROLLER_PARAMETERS', 'ControllerConfig',
    'ControllerOutput', 'ControllerStatus',
    'filtered_pseudoinverse', 'goal_from_pose', 'GoalStatus', 'obstacle_array',
    'SetpointController', 'SUBTASK_MODES', 'task_error', 'warm_up', 'wrap_angle',
]
