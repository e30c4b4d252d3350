"""
estimator_controller: the shape estimator and the controller in one process.

The two nodes as ``ros2 run trunk_vision shape_estimator`` and ``ros2 run
trunk_controller controller`` make them (same names, parameters, topics and
/diagnostics), sharing one process and one executor, with the loop's two messages
handed over in memory instead of through the middleware:

- each estimate goes to the controller in the estimator's worker thread, right after
  it is published on trunk/joint_states (``ControllerNode.take_estimate``); the
  controller does not subscribe to trunk/joint_states;
- each command goes to the estimator's filter right after it is published on
  trunk/velocity_command (``ShapeEstimatorNode.take_command``); the estimator does not
  subscribe to trunk/velocity_command.

Both topics are still published, for the robot, recorders and monitors. The
estimator's filter hears only this controller's commands: run the two apart where
something else commands the robot too (their filter then takes every command on the
topic). At the camera's
rate this saves the two messages' middleware round trips (a write to one more reader
and a take, about 35 us each way here: README, "Real time"), one process's wake-up per
frame, and their CPU on a machine the simulator or a camera driver shares. The two
nodes cannot be split across machines this way (``src/run_nodes`` control-host and
vision-host do that).

Usage::

    ros2 run trunk_system estimator_controller --ros-args --params-file FILE [-p ...]

``-p`` gives a value to every node of a process (rcl's rule): each node takes the
names it declares and leaves the other's; a name both declare (``future_tolerance``,
``diagnostics_period``, ``use_sim_time``) goes to both. Give one node's own value in
the parameters file's section of that node (``shape_estimator:`` or ``controller:``).
"""

import sys
from typing import List

from rclpy.node import Node
from trunk_controller import warm_up as warm_up_controller
from trunk_controller.controller_node import CONTROLLER_NODE_PARAMETERS, ControllerNode
from trunk_kinematics.ros_interface import spin_node
from trunk_vision import warm_up as warm_up_vision
from trunk_vision.shape_estimator_node import (ESTIMATOR_NODE_PARAMETERS, ShapeEstimatorNode,
                                               SWITCH_INTERVAL_S)


def make_nodes(**kwargs) -> List[Node]:
    """
    Return the shape estimator and the controller, joined in memory (not spun).

    ``kwargs`` go to both nodes (rclpy Node's: ``context``, ``parameter_overrides``,
    ...). If the controller fails to start, the estimator is destroyed first.
    """
    # both nodes' kernels first: the estimator's worker starts with its node, and it
    # would estimate without a controller while the controller's kernels compiled
    # (tens of seconds where a build left no cache)
    warm_up_vision()
    warm_up_controller()
    estimator = ShapeEstimatorNode(subscribe_commands=False,
                                   foreign_parameters=CONTROLLER_NODE_PARAMETERS.names(),
                                   **kwargs)
    try:
        controller = ControllerNode(subscribe_estimates=False,
                                    foreign_parameters=ESTIMATOR_NODE_PARAMETERS.names(),
                                    **kwargs)
    except BaseException:
        estimator.destroy_node()
        raise
    estimator.estimate_listeners.append(controller.take_estimate)
    controller.command_listeners.append(estimator.take_command)
    return [estimator, controller]


def main(args=None) -> int:
    """Run both nodes (ros2 run trunk_system estimator_controller)."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)   # as the estimator's own process does
    return spin_node(make_nodes, args)


if __name__ == '__main__':
    raise SystemExit(main())
