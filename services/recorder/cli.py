"""Command-line entry points of this service (registered by services.cli)."""

import argparse


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """Add this service's sub-commands to `magstep` and its `magstep report` kinds."""
