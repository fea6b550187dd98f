"""The synthetic world and recorder behind ``fusion synth``.

Analytic geometry seen by a simulated ZED2 camera and Livox Mid-40 on a
flying detector UAV, written as real ROS1 / ROS2 recordings with the default
rig's topics, plus a ground-truth sidecar of exact 2D boxes.
"""
