"""Each module registers its subcommands on the root app with `register(app)`."""
