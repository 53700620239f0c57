"""`python -m experiments.sweep`: the command line of experiments.sweep.runner."""

from experiments.sweep.runner import main

if __name__ == "__main__":
    main()
