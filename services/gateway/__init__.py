"""The gateway: terminates device connections (UDP datagrams + WebSocket control), authenticates them,
publishes their IMU and video on the bus and sends each device its own poses and control messages."""
