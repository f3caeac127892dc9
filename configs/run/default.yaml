# COLMAP's defaults everywhere (RunOptions' defaults): SIMPLE_RADIAL cameras, ratio-test
# exhaustive matching, hybrid verification, incremental mapping. Other presets change a few keys.
{}
