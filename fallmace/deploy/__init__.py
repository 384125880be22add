"""The exported policy with numpy alone (no JAX): ``from fallmace.deploy import Policy``."""

from fallmace.deploy.policy import Policy

__all__ = ["Policy"]
