#!/usr/bin/env bash
# Installs what the peer benchmarks in tools/peers need, if missing, and says what it did:
# - pip (for $PYTHON, default python3): numpy, scikit-learn (brings threadpoolctl), vtk (>= 9.4,
#   whose wheels render offscreen through EGL without an X server);
# - Debian: Mesa's EGL and OpenGL drivers, so VTK's vtkEGLRenderWindow gets a context on
#   llvmpipe (software OpenGL) on a machine without a GPU: libegl1 (glvnd's libEGL.so.1),
#   libegl-mesa0 (Mesa's EGL vendor library), libgl1-mesa-dri (the llvmpipe driver; pulls
#   libgbm1, libllvm, libdrm). With VOXMIX_PEERS_WITH_XVFB=1 also xvfb and libgl1/libglx-mesa0
#   for the GLX route (Xvfb :99), which the scripts do not need by default.
# Idempotent: a second run finds everything present and changes nothing.
# Finally it checks the route: a 64x64 EGL render whose GL_RENDERER it prints.
set -euo pipefail
PYTHON=${PYTHON:-python3}

PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri)
if [[ "${VOXMIX_PEERS_WITH_XVFB:-0}" == 1 ]]; then PKGS+=(xvfb libgl1 libglx-mesa0); fi
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "peers setup: apt-get install ${missing[*]}"
  SUDO=""
  if [[ $(id -u) -ne 0 ]]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
else
  echo "peers setup: Debian packages present: ${PKGS[*]}"
fi

pip_missing=()
"$PYTHON" -c "import numpy" 2>/dev/null || pip_missing+=(numpy)
"$PYTHON" -c "import sklearn, threadpoolctl" 2>/dev/null || pip_missing+=(scikit-learn)
"$PYTHON" - <<'EOF' 2>/dev/null || pip_missing+=("vtk>=9.4")
import vtkmodules
major, minor = (int(x) for x in vtkmodules.__version__.split(".")[:2])
raise SystemExit(0 if (major, minor) >= (9, 4) else 1)
EOF
if ((${#pip_missing[@]})); then
  echo "peers setup: $PYTHON -m pip install ${pip_missing[*]}"
  "$PYTHON" -m pip install -q "${pip_missing[@]}"
else
  echo "peers setup: pip packages present: numpy scikit-learn vtk"
fi
"$PYTHON" -c "import numpy, sklearn, vtkmodules; print('peers setup: numpy', numpy.__version__, \
'scikit-learn', sklearn.__version__, 'vtk', vtkmodules.__version__)"

# Check the offscreen OpenGL route the VTK peer uses (stderr of VTK is kept quiet).
VTK_DEFAULT_OPENGL_WINDOW=${VTK_DEFAULT_OPENGL_WINDOW:-vtkEGLRenderWindow} "$PYTHON" - <<'EOF'
import vtkmodules.vtkRenderingOpenGL2  # noqa: F401
from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow
w = vtkRenderWindow()
w.SetOffScreenRendering(1)
w.AddRenderer(vtkRenderer())
w.SetSize(64, 64)
w.Render()
r = [l.split(":", 1)[1].strip() for l in (w.ReportCapabilities() or "").splitlines()
     if l.startswith("OpenGL renderer string")]
print("peers setup: offscreen OpenGL:", w.GetClassName(), "renderer:", r[0] if r else "NONE")
if not r:
    raise SystemExit("peers setup: no OpenGL context; try VOXMIX_PEERS_WITH_XVFB=1 and "
                     "Xvfb :99 with DISPLAY=:99 VTK_DEFAULT_OPENGL_WINDOW=vtkXOpenGLRenderWindow")
EOF
