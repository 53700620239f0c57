"""`python -m experiments.maze`: the command line of experiments.maze.training."""

from experiments.maze.training import main

if __name__ == "__main__":
    main()
