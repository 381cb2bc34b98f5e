# Sourced by the check scripts that run another project's code in a venv of its own (LeRobot's reader,
# LeRobot itself). The working directory is the repository root.
#
#   venv_stale LABEL VENV WANT    true when VENV's stamp (VENV/.unilact-LABEL) is not WANT: missing, or
#                                 written for other packages
#   venv_new LABEL VENV PKG...    a fresh VENV holding PKG... (its pip log: VENV/pip.log)
#   venv_pip LABEL VENV WHAT ARG...   `pip install -q ARG...` into VENV; on failure, the log's tail
#                                 and "LABEL: WHAT failed", exit 1
#   venv_stamp LABEL VENV WANT    records that VENV now holds WANT
#   work_folder LABEL GIVEN       sets $work: GIVEN (created) or, when empty, a temp dir removed on exit
#   run_logged LABEL LOG WHAT CMD...  CMD > LOG 2>&1; on failure, the log's tail and "LABEL: WHAT failed"

venv_stale() {
  local stamp="$2/.unilact-$1"
  [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$3" ]
}

venv_new() {
  local label="$1" venv="$2" python_bin="${PYTHON:-$(command -v python3.11 || command -v python3)}"
  shift 2
  echo "$label: building $venv with $* (first run: several GB)"
  rm -rf "$venv"
  "$python_bin" -m venv "$venv"
  : > "$venv/pip.log"
  venv_pip "$label" "$venv" "pip install of $*" "$@"
}

venv_pip() {
  local label="$1" venv="$2" what="$3"
  shift 3
  if ! "$venv/bin/pip" install -q "$@" >> "$venv/pip.log" 2>&1; then
    tail -n 20 "$venv/pip.log"
    echo "$label: $what failed (whole log: $venv/pip.log)" >&2
    exit 1
  fi
}

venv_stamp() {
  echo "$3" > "$2/.unilact-$1"
}

work_folder() {
  if [ -n "$2" ]; then
    work="$2"
    mkdir -p "$work"
  else
    work="$(mktemp -d)"
    trap 'rm -rf "$work"' EXIT
  fi
  echo "$1: work files in $work"
}

run_logged() {
  local label="$1" log="$2" what="$3"
  shift 3
  if ! "$@" > "$log" 2>&1; then
    tail -n 30 "$log"
    echo "$label: $what failed (whole log: $log)" >&2
    exit 1
  fi
}
