"""Tools that run the other parts together.

rollout.py         laser-rollout: recorder, policy node and bridge as separate processes
demo.py            laser-demo (make demo): a closed-loop rollout of the shipped policy
live_view_node.py  laser_live_view: a run's topics, live in Foxglove over WebSocket
"""
