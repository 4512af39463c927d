<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of fjm's processes on one host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST):
  user data over UDP on 127.0.0.1, not over shared memory. rmw_fastrtps adds a shared-memory
  transport under LOCALHOST whatever a profile says; with this default unicast locator no endpoint
  announces a shared-memory locator, so no writer ever opens another process's port. Opening one
  runs Fast DDS's health check of the port, which sleeps up to a third of its 1 s timeout (333 ms)
  in the thread that sends, holding the writer: the controller's tick stalled 333 ms in 3 of 30
  starts of a subscriber without it, and in none of 30 with it (fjm_description/fjm_description/dds_env.py).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="fjm_loopback_udp" is_default_profile="true">
    <rtps>
      <defaultUnicastLocatorList>
        <locator>
          <udpv4>
            <address>127.0.0.1</address>
          </udpv4>
        </locator>
      </defaultUnicastLocatorList>
    </rtps>
  </participant>
</profiles>
