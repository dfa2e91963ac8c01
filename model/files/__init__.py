"""Model files on disk: the frozen CLIP (`clip`), the export directory `g3dlf export` writes and everything
loads (`export`), and the import of the reference code's ``3dff.pth`` (`reference`)."""
