"""`python -m experiments.modes`: the command line of experiments.modes.maze."""

from experiments.modes.maze import main

if __name__ == "__main__":
    main()
