"""``python -m rangekit.synth ROOT``: regenerate the KITTI-layout fixtures under ROOT."""
from .fixtures import main

main()
