from ici_cli.cli.main import main

main()
