<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the trunk workspace (FASTRTPS_DEFAULT_PROFILES_FILE).
  The one change from Fast DDS's defaults: a 16 MiB shared-memory segment per
  participant (default 0.5 MiB) and a deeper port queue. With the default, a writer
  of 256 x 256 images (64 KiB) at 955 Hz has about 7 frames of buffer; a reader that
  is descheduled for ~7 ms on a loaded 2-core machine loses frames, best effort or
  reliable. UDPv4 stays for discovery and for other hosts.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>trunk_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
      <port_queue_capacity>1024</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>trunk_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="trunk_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>trunk_shm</transport_id>
        <transport_id>trunk_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
