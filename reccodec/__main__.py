from reccodec.cli import main

main()
