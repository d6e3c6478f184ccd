"""`python -m agents --scenario FILE --car ID`: run one car process (see formation.car_process)."""

from formation.car_process import main

if __name__ == "__main__":
    raise SystemExit(main())
