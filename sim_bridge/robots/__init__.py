"""Robots the project does not model in OGBench, standing in for a user's own robot: each speaks
standard messages only, so that its recordings go through the generic path (docs/own-robot.md)."""
