"""The workspace's DDS settings and its Fast DDS profile, installed with the package."""
import glob
import os
import xml.etree.ElementTree as ET

import pytest
from trunk_tools.dds import dds_environment, PROFILE_PATH
from trunk_tools.run import packages

NS = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}


def _segment_size(path):
    root = ET.parse(path).getroot()
    sizes = [int(e.text) for e in root.iterfind('.//f:transport_descriptor/f:segment_size', NS)]
    assert len(sizes) == 1
    return sizes[0]


def test_profile_path_is_the_16_mib_profile():
    assert os.path.basename(PROFILE_PATH) == 'fastdds_profile.xml'
    assert _segment_size(PROFILE_PATH) == 16 * 1024 * 1024


def test_profile_is_installed_as_package_data():
    prefix = packages().get('trunk_tools')
    if prefix is None:
        pytest.skip('trunk_tools is not in the ament index (source install/setup.bash)')
    (installed,) = glob.glob(os.path.join(prefix, 'lib', 'python*', 'site-packages',
                                          'trunk_tools', 'fastdds_profile.xml'))
    assert _segment_size(installed) == 16 * 1024 * 1024


def test_environment_for_fastdds_and_others():
    env = dds_environment({'PATH': '/bin'}, domain_id=7)
    assert env['ROS_DOMAIN_ID'] == '7'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == PROFILE_PATH
    assert env['PATH'] == '/bin'
    cyclone = dds_environment({'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}, localhost=False)
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in cyclone
    assert 'ROS_AUTOMATIC_DISCOVERY_RANGE' not in cyclone
    chosen = dds_environment({'FASTDDS_DEFAULT_PROFILES_FILE': '/mine.xml'})
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in chosen
    assert chosen['FASTDDS_DEFAULT_PROFILES_FILE'] == '/mine.xml'
