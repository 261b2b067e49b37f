"""Motion capture beside the robot (``rada hardware --mocap TYPE[:HOST]``): source, client."""
