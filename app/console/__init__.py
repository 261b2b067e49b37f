"""The browser console: teleop, session loop and its process, hardware session, dashboard, 3D
scene."""
