"""`python -m experiments.opponent`: the command line of experiments.opponent.training."""

from experiments.opponent.training import main

if __name__ == "__main__":
    main()
