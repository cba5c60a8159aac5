# Sourced by the research shell scripts: the evaluate flags of each short setting name they take.
#   pm: policy mismatch; dm: dynamics mismatch (1.5x traffic); st: 2x traffic.
setting_flags() {
  case $1 in
    pm) echo "--setting policy-mismatch" ;;
    dm) echo "--setting dynamics-mismatch" ;;
    st) echo "--setting dynamics-mismatch --density-factor 2" ;;
    *) echo "unknown setting $1 (pm, dm or st)" >&2; return 2 ;;
  esac
}
