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
# 955 fps), 0.55 m off the trunk's axis and 1.55 m along it, looking back at the
# trunk's middle (z = 0.42 m) from beyond the tip, obliquely, so that the plates,
# whose faces look along the tangent towards the tip, are seen and do not hide each
# other. R0, x0 map base coordinates into the camera's: m = R0 X + x0; they are
# trunk_kinematics.transforms.look_at(eye=(0.55, 0, 1.55), target=(0, 0, 0.42),
# up=(1, 0, 0)).
#
# Plates: ArUco DICT_4X4_50, marker id s at the end of section s, 0.10 m square,
# centred 0.09 m off the backbone along the end frame's y axis (a bracket), so that
# the next section's body (radius 0.03 m) does not cover the pattern.
/**:
  ros__parameters:
    section_lengths: [0.24, 0.22, 0.20, 0.18]
    max_bend: [1.2, 1.2, 1.2, 1.2]
    workspace_bend: 0.6
    body_radius: 0.03
    q_ref: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    camera_rotation: [0.0, -1.0, 0.0,
                      -0.899150472103, 0.0, 0.437639610316,
                      -0.437639610316, 0.0, -0.899150472103]
    camera_translation: [0.0, -0.183808636333, 1.634385017433]
    image_width: 256
    image_height: 256
    camera_matrix: [270.0, 0.0, 128.0,
                    0.0, 270.0, 128.0,
                    0.0, 0.0, 1.0]
    distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
    marker_size: 0.10
    marker_offset: [0.0, 0.09]
