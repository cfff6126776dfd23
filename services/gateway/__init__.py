"""The gateway: terminates device connections (UDP datagrams + WebSocket control), authenticates them,
publishes their IMU and video on the bus and sends each device its own poses and control messages, its
alignment and its space's anchors, and takes its anchor requests to the space's global map."""
