from etpo.cli import entry

entry()
