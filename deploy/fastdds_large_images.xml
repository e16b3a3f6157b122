<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for full-size camera frames on one host (docs/deploy.md, "Full-size camera frames").

  Fast DDS's default shared-memory segment is 512 KB, smaller than one 640x480 frame (900 KB in bgr8); a
  best-effort sample that does not fit is lost, and never resent (ros2/rmw_fastrtps issue 739). This profile
  gives the shared-memory transport a larger segment and keeps UDPv4 for discovery and for other hosts. The
  segment holds the frames a process sends, so it is the camera driver's process that needs it:

      export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/deploy/fastdds_large_images.xml   # before the robot's launch

  deploy/policy_node.py and deploy/sim_robot.py load it themselves unless FASTDDS_DEFAULT_PROFILES_FILE is set
  or a DEFAULT_FASTDDS_PROFILES.xml lies in the working directory. The size is measured
  (benchmarks/bench_ros_transport.py, docs/benchmarks.md): 8 MiB is the smallest of 2, 3, 4, 8 and 16 MiB that
  lost no 640x480 and no 1280x720 frame at 30 Hz in transport on one host, idle or with both cores busy.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm_large_images</transport_id>
        <type>SHM</type>
        <segment_size>8388608</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>udpv4</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="omni_distill_large_images" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm_large_images</transport_id>
          <transport_id>udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
