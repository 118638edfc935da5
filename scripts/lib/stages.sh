# Sourced by .ci/run and scripts/test-all.sh: `stage NAME` starts a named stage (and prints
# "== NAME"); `stages_report` prints each finished stage's wall time, so a log shows where the
# time went.
stage_start=$SECONDS
stage_name=""
stage_lines=""
stage() {
  if [ -n "$stage_name" ]; then
    stage_lines+="$(printf '%6ds  %s' $((SECONDS - stage_start)) "$stage_name")"$'\n'
  fi
  stage_name="$1"
  stage_start=$SECONDS
  if [ -n "$1" ]; then echo "== $1"; fi
}
stages_report() {
  stage ""
  echo "== stage times ($1)"
  printf '%s' "$stage_lines"
}
