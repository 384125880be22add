"""The full-body side: the MJX scene, contact forces and the impulse metric, projection, IK, controllers, rollouts."""
