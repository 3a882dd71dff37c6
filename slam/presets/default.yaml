# Preset "default": sessions of a source format without a preset of its own.
#
# It changes nothing: the run uses the paper's defaults as slam/config.py defines them (see
# `gslog config show --preset default` for every value). A preset file holds only the keys a
# dataset needs to differ in; it is applied before a --config file and --set overrides, which
# win over it. Keys are checked like a --config file's: an unknown key is an error.
{}
