"""The old name of `experiments.aircombat.demo`, kept so that the documented `python -m experiments.aircombat_demo`
works."""

from experiments.aircombat.demo import main

if __name__ == "__main__":
    main()
