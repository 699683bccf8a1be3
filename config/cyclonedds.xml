<?xml version="1.0" encoding="UTF-8"?>
<!--
  Cyclone DDS configuration shipped with lidar_registration: LOOPBACK ONLY.

  Every process of the graph (nodes, play, record) talks on 127.0.0.1 / interface lo,
  multicast is disabled and discovery uses unicast peers on 127.0.0.1 (one port pair per
  participant index; each process is one participant, 32 indices are probed).

  For a robot, copy this file and set its own interfaces and discovery settings;
  keep the socket receive buffer: 130,000-point clouds (2.9 MB per message) collapse with
  Cyclone's default buffer. The kernel caps the buffer at net.core.rmem_max, so set
  `sysctl -w net.core.rmem_max=8388608` (or more) on the robot (docs/LIVE.md).

  Used when CYCLONEDDS_URI is not set (the dds backend passes it to the Domain); a user's
  CYCLONEDDS_URI always wins.
-->
<CycloneDDS xmlns="https://cdds.io/config"
            xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
            xsi:schemaLocation="https://cdds.io/config https://raw.githubusercontent.com/eclipse-cyclonedds/cyclonedds/master/etc/cyclonedds.xsd">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface name="lo"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
    </General>
    <Discovery>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>
      <Peers>
        <Peer address="127.0.0.1"/>
      </Peers>
    </Discovery>
    <Internal>
      <SocketReceiveBufferSize min="4MB"/>
    </Internal>
  </Domain>
</CycloneDDS>
