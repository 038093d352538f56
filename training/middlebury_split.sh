# The Middlebury split of training runs 2 and 3 (issue 18), sourced by their
# command.sh: 11 scenes to train on (views 1 and 5 as references, the other
# five as sources only) and 5 held out from every training run and choice,
# used only to validate and to report.
M=../shared/data/middlebury
export REAL="$M/Baby1 $M/Books $M/Bowling2 $M/Cloth1 $M/Cloth2 $M/Lampshade2 $M/Midd1 $M/Monopoly $M/Plastic $M/Rocks2 $M/Wood1"
export VAL_REAL="$M/Baby3 $M/Cloth4 $M/Dolls $M/Lampshade1 $M/Wood2"
export TRAIN_SEEDS="" VAL_SEEDS=""
