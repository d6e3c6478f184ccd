"""`python -m formation ...`: the same as the `formation` command."""

from formation.cli.app import main

if __name__ == "__main__":
    raise SystemExit(main())
