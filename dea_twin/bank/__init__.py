"""A bank of actuators: N heterogeneous twins stepped together by one vectorised kernel.

See :class:`~dea_twin.bank.integrator.BankIntegrator`.
"""
from .integrator import FULL_STATE_SIZE, BankIntegrator, BankResult, pure_bank_kernel

__all__ = ["BankIntegrator", "BankResult", "pure_bank_kernel", "FULL_STATE_SIZE"]
