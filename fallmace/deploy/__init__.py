"""The exported policy with numpy alone (no JAX): ``from fallmace.deploy import Policy``. A bad input raises
``InputError`` (``InputTypeError`` for a wrong type); ``fallmace/deploy/policy.py`` states the contract."""

from fallmace.deploy.policy import InputError, InputTypeError, Policy

__all__ = ["InputError", "InputTypeError", "Policy"]
