"""The adapters' exception (msg_adapters depends on numpy only, not on rolls_core)."""


class AdapterError(ValueError):
    """A ROS message that cannot be turned into arrays; the message names the input and problem."""
