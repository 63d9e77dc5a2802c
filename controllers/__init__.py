"""Decisions: MPC, observers and baseline controllers (built on `toolbox`)."""
