from keyplaces.app.cli import main

main()
