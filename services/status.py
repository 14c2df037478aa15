"""Placeholder, replaced by the foundation."""

import argparse


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """Add this module's sub-commands."""
