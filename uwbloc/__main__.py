from uwbloc.cli.app import entry

entry()
