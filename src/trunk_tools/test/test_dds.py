"""The workspace's DDS settings and its two Fast DDS profiles, installed with the package."""
import glob
import os
import xml.etree.ElementTree as ET

import pytest
from trunk_tools.dds import (dds_environment, PROFILE_PATH, profile_path, Transport,
                             UDP_PROFILE_PATH)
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


def _udp_settings(path):
    root = ET.parse(path).getroot()
    types = [e.text for e in root.iterfind('.//f:transport_descriptor/f:type', NS)]
    (udp,) = root.iterfind('.//f:transport_descriptor', NS)
    builtin = root.find('.//f:participant/f:rtps/f:useBuiltinTransports', NS).text
    return types, builtin, {c.tag.split('}')[1]: c.text for c in udp}


def test_udp_profile_is_udp_only_with_buffers_for_955_hz_of_images():
    types, builtin, udp = _udp_settings(UDP_PROFILE_PATH)
    assert types == ['UDPv4'] and builtin == 'false'   # no shared memory, no builtins
    image = 256 * 256                                  # mono8 bytes of one frame
    # each socket buffer holds 100 frames: > 100 ms of one 955 Hz camera
    assert int(udp['sendBufferSize']) >= 100 * image
    assert int(udp['receiveBufferSize']) >= 100 * image
    assert int(udp['maxMessageSize']) <= 65500         # what one datagram carries


def test_profiles_are_installed_as_package_data():
    prefix = packages().get('trunk_tools')
    if prefix is None:
        pytest.skip('trunk_tools is not in the ament index (source install/setup.bash)')

    def installed(name):
        (path,) = glob.glob(os.path.join(prefix, 'lib', 'python*', 'site-packages',
                                         'trunk_tools', name))
        return path
    assert _segment_size(installed('fastdds_profile.xml')) == 16 * 1024 * 1024
    assert _udp_settings(installed('fastdds_udp_profile.xml'))[0] == ['UDPv4']


def test_transport_chooses_the_profile():
    assert profile_path('udp') == UDP_PROFILE_PATH
    assert profile_path(Transport.SHM) == PROFILE_PATH
    assert profile_path(env={}) == PROFILE_PATH                 # the default: one host
    by_argument = dds_environment({'PATH': '/bin'}, transport='udp')
    assert by_argument['FASTRTPS_DEFAULT_PROFILES_FILE'] == UDP_PROFILE_PATH
    assert by_argument['TRUNK_DDS_TRANSPORT'] == 'udp'          # children choose the same
    by_env = dds_environment({'TRUNK_DDS_TRANSPORT': 'UDP'})
    assert by_env['FASTRTPS_DEFAULT_PROFILES_FILE'] == UDP_PROFILE_PATH
    # the SHM profile bootstrap exported is the workspace's own: the transport replaces it
    shell = dds_environment({'FASTRTPS_DEFAULT_PROFILES_FILE': PROFILE_PATH,
                             'TRUNK_DDS_TRANSPORT': 'udp'})
    assert shell['FASTRTPS_DEFAULT_PROFILES_FILE'] == UDP_PROFILE_PATH
    back = dds_environment(shell, transport='shm')
    assert back['FASTRTPS_DEFAULT_PROFILES_FILE'] == PROFILE_PATH
    # a profile of the user's own wins over the transport
    mine = dds_environment({'FASTRTPS_DEFAULT_PROFILES_FILE': '/mine.xml'}, transport='udp')
    assert mine['FASTRTPS_DEFAULT_PROFILES_FILE'] == '/mine.xml'
    with pytest.raises(ValueError, match='tcp'):
        dds_environment({'TRUNK_DDS_TRANSPORT': 'tcp'})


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
