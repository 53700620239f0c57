"""`python -m experiments.references`: the command line of experiments.references.command."""

from experiments.references.command import main

if __name__ == "__main__":
    main()
