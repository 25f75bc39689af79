"""Hand kinematics and retargeting to the Sharpa Wave hand."""
