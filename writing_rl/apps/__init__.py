"""The command line, benchmarks and demos: the one room that may see every package.

`cli` (the `inhand` command, one function per subcommand), `bench` (the speed benchmarks that
print JSON), `demo` (`inhand sim-demo`) and `estimate_eval` (`inhand estimate`). Nothing in the
other rooms imports from here.
"""
