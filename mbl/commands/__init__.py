"""One module per `mars-mbl` subcommand; each is thin: parse, call one library function, print."""
