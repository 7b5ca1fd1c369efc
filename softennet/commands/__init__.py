"""One module per ``softennet`` subcommand, each with ``register(subparsers)``; keep imports lazy."""
