"""The `hilgw` command line (placeholder until the foundation CLI lands)."""

import argparse


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hilgw")
    parser.parse_args(argv)
    return 0
