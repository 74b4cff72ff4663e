"""jaxrecon: the robot's mind. It knows its own robot model, the shelf's geometry, the camera
and what it has observed, and talks to a world only through :mod:`jaxrecon.env`."""

__version__ = "0.1.0"
