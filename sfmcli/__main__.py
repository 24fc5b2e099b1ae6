from sfmcli.cli import main

main()
