"""The bridge: an OGBench/MuJoCo task behind the topics of docs/topics.md.

simulation.py   Simulation: the ROS-free core (reset, step, the action checks)
camera.py       rendered camera frames (JPEG/PNG) of the simulation
bridge_node.py  sim_bridge_node: publishes observations, applies action chunks
"""
