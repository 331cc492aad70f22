"""The rangekit command line: thin Typer commands over the library."""
