"""The ROS 2 side shared by the nodes (imports rclpy): names and QoS, parameters, diagnostics,
the graph, callbacks with the message info, the node runner. The algorithms stay in the pure modules."""
