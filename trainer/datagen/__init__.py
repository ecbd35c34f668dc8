"""Dataset generators: rollouts of scripted behaviour policies written as Minari datasets."""
