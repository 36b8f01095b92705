"""The cells the grid checks run on: the spec's covers streamed in blocks (``grids``), cells that are boxes
in the relation's coordinates (``coordinates``), and C3 on adaptive cells split where a check is only
inconclusive (``refine``) through the bound levels (``levels``). Uses ``certifier.bounds``; knows nothing of how blocks are run."""
