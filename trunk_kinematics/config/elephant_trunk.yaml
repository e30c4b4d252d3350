# The simulated Clemson Elephant Trunk and its fixed camera: one parameters file that
# every node reads (--params-file). The `/**` section is what all nodes share; each
# node's own section follows under its default node name.
#
# Robot: 4 constant-curvature sections (paper Section 2). The paper gives no lengths;
# these (0.24, 0.22, 0.20, 0.18 m, 0.84 m in all, tapering towards the tip as the
# trunk does) are of the trunk's size. Mechanical bend limit |kappa l| <= 1.2 rad per
# section (about 69 deg); the default workspace, where goals and tests draw random
# configurations, is |kappa l| <= 0.6 rad.
#
# Camera: a 256 x 256 pinhole camera (the paper's DALSA CA-D60256W is 256 x 256 at
# 955 fps), f = 290 px, 0.8 m off the trunk's axis and 1.4 m along it, looking back at
# the trunk's middle (z = 0.42 m) from beyond the tip, obliquely (about 39 deg off
# the axis), so that the plates, whose faces look along the tangent towards the tip,
# are seen and, in the straight reference pose, do not hide each other. R0, x0 map
# base coordinates into the camera's: m = R0 X + x0; they are
# trunk_kinematics.transforms.look_at(eye=(0.8, 0, 1.4), target=(0, 0, 0.42),
# up=(1, 0, 0)).
#
# Plates: ArUco DICT_4X4_50, marker id s at the end of section s, 0.10 m square,
# centred 0.14 m off the backbone along the end frame's y axis (a bracket), so that
# neither the next section's body (radius 0.03 m) nor the next plate covers it in the
# straight pose. Markers project to about 13-37 px (median ~21 px) in the default
# workspace; the simulator reports a marker under 14 px as too small to be read. One camera cannot see every plate everywhere: sections that bend the
# tip plates away, or twist a bracket behind the body, hide them (about half of the
# plates of a random workspace shape are fully seen); the estimator reports what it
# cannot observe as not valid. The paper proposes more cameras for that.
/**:
  ros__parameters:
    section_lengths: [0.24, 0.22, 0.20, 0.18]
    max_bend: [1.2, 1.2, 1.2, 1.2]
    workspace_bend: 0.6
    body_radius: 0.03
    q_ref: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    camera_rotation: [0.0, -1.0, 0.0,
                      -0.774661200143, 0.0, 0.632376489912,
                      -0.632376489912, 0.0, -0.774661200143]
    camera_translation: [0.0, -0.265598125763, 1.590426872129]
    image_width: 256
    image_height: 256
    camera_matrix: [290.0, 0.0, 128.0,
                    0.0, 290.0, 128.0,
                    0.0, 0.0, 1.0]
    distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
    marker_size: 0.10
    marker_offset: [0.0, 0.14]

# Each node's own parameters have their defaults in its parameter table (the controller's:
# trunk_controller.controller.CONTROLLER_PARAMETERS and the node's CONTROLLER_NODE_PARAMETERS;
# the README lists them). A node's section here holds only what differs from its table;
# today nothing does. For example:
#
# trunk_controller:
#   ros__parameters:
#     beta: [2.0, 2.0, 2.0, 1.0, 1.0]
