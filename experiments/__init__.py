"""What a user runs on the agent and the services (the top layer): serial training, evaluation and
tables, the guessing game, recordings, benchmarks."""
