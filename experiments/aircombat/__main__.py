"""`python -m experiments.aircombat`: the command line of experiments.aircombat.training."""

from experiments.aircombat.training import main

if __name__ == "__main__":
    main()
