"""Command modules of the `stickslip` CLI; each exposes ``register(subparsers)``."""
