"""Command-line tools on top of the core and io: analyze (recorded bags), demo, reproduce, plots."""
