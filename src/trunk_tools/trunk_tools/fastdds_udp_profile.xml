<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the trunk workspace for hosts on a network (UDP only, no shared
  memory): FASTRTPS_DEFAULT_PROFILES_FILE, or TRUNK_DDS_TRANSPORT=udp (trunk_tools.dds).
  Use it on every host when vision and control run on different machines; on one host
  the shared-memory profile fastdds_profile.xml is faster and stays the default.

  Sizing: one 256 x 256 mono8 image is 64 KiB, at 955 Hz 62.6 MB/s (500 Mbit/s) per
  camera; a datagram carries at most 64 KiB, so an image goes as two fragments. The
  8 MiB socket buffers hold ~128 images (~130 ms of one camera at 955 Hz), so a reader
  descheduled for tens of ms or a burst of several cameras does not overflow the kernel
  queue. The kernel caps them at net.core.rmem_max / net.core.wmem_max (Linux's default
  is 208 KiB: ~3 images): set both to at least 8388608 on every host (README, "Two
  machines"). Commands, estimates and /clock are a few hundred bytes each.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>trunk_udp_only</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>8388608</sendBufferSize>
      <receiveBufferSize>8388608</receiveBufferSize>
      <maxMessageSize>65500</maxMessageSize>
      <maxInitialPeersRange>8</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="trunk_participant_udp" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>trunk_udp_only</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <sendSocketBufferSize>8388608</sendSocketBufferSize>
      <listenSocketBufferSize>8388608</listenSocketBufferSize>
    </rtps>
  </participant>
</profiles>
