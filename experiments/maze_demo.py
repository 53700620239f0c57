"""The old name of `experiments.maze.demo`, kept so that the documented `python -m experiments.maze_demo` works."""

from experiments.maze.demo import cli

if __name__ == "__main__":
    cli()
