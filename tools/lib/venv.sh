# Shared helpers of the venv set-up scripts (tools/setup_*_venv.sh); source it, do not run it:
#   . "$(dirname "${BASH_SOURCE[0]}")/lib/venv.sh"

# find_python VAR VERSION WHAT: set VAR to a Python interpreter of VERSION ("3.11": exactly 3.11;
# "3.9+": 3.9 or newer, 3.11 preferred). $VAR already set (by the caller's environment) wins.
# Looks on PATH, in pyenv's versions (when pyenv is installed) and in /usr/bin; exits with what to
# install when none is found.
find_python() {
  local var="$1" want="$2" what="$3" cand check root
  if [ -n "${!var:-}" ]; then
    return 0
  fi
  if [ "$want" = "3.11" ]; then
    check='import sys; assert sys.version_info[:2] == (3, 11)'
  else
    check='import sys; assert sys.version_info >= (3, 9)'  # "3.9+"
  fi
  local cands=(python3.11)
  if command -v pyenv >/dev/null 2>&1; then
    root="$(pyenv root 2>/dev/null || true)"
    [ -n "$root" ] && cands+=("$root"/versions/3.11*/bin/python3.11)
  fi
  cands+=(/usr/bin/python3.11 /usr/local/bin/python3.11)
  [ "$want" != "3.11" ] && cands+=(python3)
  for cand in "${cands[@]}"; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c "$check" 2>/dev/null; then
      printf -v "$var" '%s' "$cand"
      return 0
    fi
  done
  echo "no Python $want found for $what. Install Python 3.11 (Debian/Ubuntu: apt-get install python3.11 python3.11-venv;" \
       "or 'uv python install 3.11'; or pyenv install 3.11), or set $var=/path/to/python3.11" >&2
  exit 1
}

# need_shared_lib PATTERN "DEB PACKAGES" WHAT: the shared library (an ldconfig -p pattern) must be
# present; installed with apt-get when missing and we are root, else exit saying what to install.
need_shared_lib() {
  local pattern="$1" pkgs="$2" what="$3"
  if ldconfig -p 2>/dev/null | grep -qE "$pattern"; then
    return 0
  fi
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing $pkgs ($what)"
    # shellcheck disable=SC2086
    apt-get install -y -qq --no-install-recommends $pkgs >/dev/null 2>&1 \
      || { apt-get update -qq && apt-get install -y -qq --no-install-recommends $pkgs >/dev/null; }
    return 0
  fi
  echo "$what needs $pkgs (Debian/Ubuntu: apt-get install $pkgs, as root)" >&2
  exit 1
}

# make_venv PYTHON VENV: create VENV with PYTHON unless it exists.
make_venv() {
  if [ ! -x "$2/bin/python" ]; then
    "$1" -m venv "$2"
  fi
}
