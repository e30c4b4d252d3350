# The simulated Clemson Elephant Trunk, its marker collars and its four fixed cameras:
# one parameters file that every node reads (--params-file). The `/**` section is what
# all nodes share; each node's own section follows under its default node name, and
# holds only what differs from that node's declared defaults.
#
# Robot: 4 constant-curvature sections (paper Section 2). The paper gives no lengths;
# these (0.24, 0.22, 0.20, 0.18 m, 0.84 m in all, tapering towards the tip as the
# trunk does) are of the trunk's size. Mechanical bend limit |kappa l| <= 1.2 rad per
# section (about 69 deg); the default workspace, where goals and tests draw random
# configurations, is |kappa l| <= 0.6 rad.
#
# Markers (rig: collar): at the end of each section a square collar, a 0.14 m square
# tube clamped round the 0.06 m body, carries four ArUco DICT_4X4_50 markers of 0.10 m,
# one on each outer face (face centres 0.07 m from the backbone, facing radially out,
# marker tops towards the tip). Face k of section s sits at (s - 1) pi/4 + k pi/2 from
# the end frame's x axis (neighbouring collars interleave) and carries id 4 (s - 1) +
# k + 1: ids 1-4 at section 1's end ... 13-16 at the tip.
#
# Cameras: four 256 x 256 cameras (the paper's DALSA CA-D60256W is 256 x 256 at
# 955 fps) with f = 240 px (56 deg field of view), fixed around the robot (paper
# Section 5: several cameras "to cover the whole workspace"): 1.2 m from the trunk's
# axis at azimuths 0, 90, 180 and 270 deg, 0.5 m above the base, each looking at
# (0, 0, 0.4) m; R0, x0 map base coordinates into each camera's: m = R0 X + x0; they
# are trunk_kinematics.look_at(eye=(1.2 cos a, 1.2 sin a, 0.5), target=(0, 0, 0.4),
# up=(0, 0, 1)). Markers project to about 14-30 px.
/**:
  ros__parameters:
    section_lengths: [0.24, 0.22, 0.20, 0.18]
    max_bend: [1.2, 1.2, 1.2, 1.2]
    workspace_bend: 0.6
    body_radius: 0.03
    q_ref: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    aruco_dictionary: DICT_4X4_50
    rig: collar
    marker_size: 0.10
    collar_faces: 4
    collar_radius: 0.07
    collar_along: 0.0
    collar_twist: 0.785398163397
    marker_first_id: 1
    camera_names: [cam0, cam1, cam2, cam3]
    cam0:                      # azimuth 0 deg
      camera_matrix: [240.0, 0.0, 127.5, 0.0, 240.0, 127.5, 0.0, 0.0, 1.0]
      distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
      image_width: 256
      image_height: 256
      rotation: [0.0, 1.0, 0.0,
                 0.0830454798537, 0.0, -0.996545758245,
                 -0.996545758245, 0.0, -0.0830454798537]
      translation: [0.0, 0.398618303298, 1.23737764982]
    cam1:                      # azimuth 90 deg
      camera_matrix: [240.0, 0.0, 127.5, 0.0, 240.0, 127.5, 0.0, 0.0, 1.0]
      distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
      image_width: 256
      image_height: 256
      rotation: [-1.0, 0.0, 0.0,
                 0.0, 0.0830454798537, -0.996545758245,
                 0.0, -0.996545758245, -0.0830454798537]
      translation: [0.0, 0.398618303298, 1.23737764982]
    cam2:                      # azimuth 180 deg
      camera_matrix: [240.0, 0.0, 127.5, 0.0, 240.0, 127.5, 0.0, 0.0, 1.0]
      distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
      image_width: 256
      image_height: 256
      rotation: [0.0, -1.0, 0.0,
                 -0.0830454798537, 0.0, -0.996545758245,
                 0.996545758245, 0.0, -0.0830454798537]
      translation: [0.0, 0.398618303298, 1.23737764982]
    cam3:                      # azimuth 270 deg
      camera_matrix: [240.0, 0.0, 127.5, 0.0, 240.0, 127.5, 0.0, 0.0, 1.0]
      distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
      image_width: 256
      image_height: 256
      rotation: [1.0, 0.0, 0.0,
                 0.0, -0.0830454798537, -0.996545758245,
                 0.0, 0.996545758245, -0.0830454798537]
      translation: [0.0, 0.398618303298, 1.23737764982]

# Each node's own parameters have their defaults in its parameter table (the controller's:
# trunk_controller.controller.CONTROLLER_PARAMETERS and the node's CONTROLLER_NODE_PARAMETERS;
# the README lists them). A node's section here holds only what differs from its table;
# today nothing does. For example:
#
# trunk_controller:
#   ros__parameters:
#     beta: [2.0, 2.0, 2.0, 1.0, 1.0]
