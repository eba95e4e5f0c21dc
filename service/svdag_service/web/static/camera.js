// The camera of render.png, in JavaScript: the formula of svdag_service/tracer/camera.py
// (its docstring is the definition), written once more for the viewer's orbit controls.
// The viewer starts from the numbers GET /dag/{id}/camera computed with the Python one;
// the browser tests check that both agree. Grid coordinates throughout.

export const MARGIN = 1.02; // the grid's sphere is made this much larger
export const BOX_MARGIN = 1.05; // the distance that just fits the box, this much larger
const LIGHT_WEIGHTS = [-0.35, 0.75, -0.55]; // of right, up and forward

const add = (a, b, s = 1) => [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const cross = (a, b) => [
  a[1] * b[2] - a[2] * b[1],
  a[2] * b[0] - a[0] * b[2],
  a[0] * b[1] - a[1] * b[0],
];
const unit = (a) => {
  const norm = Math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
  return [a[0] / norm, a[1] / norm, a[2] / norm];
};
const radians = (deg) => (deg * Math.PI) / 180;

const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

/** back (from the centre towards the eye), unit right and unit up. */
function directions(azimuth, elevation) {
  const az = radians(azimuth);
  const el = radians(elevation);
  const back = [Math.cos(el) * Math.sin(az), Math.sin(el), Math.cos(el) * Math.cos(az)];
  const forward = scale(back, -1);
  let worldUp = [0, 1, 0];
  if (Math.abs(Math.cos(el)) < 1e-9) {
    // straight above or below: turn the view by azimuth
    worldUp = scale([-Math.sin(az), 0, -Math.cos(az)], el < 0 ? -1 : 1);
  }
  const right = unit(cross(forward, worldUp));
  return { back, right, up: cross(right, forward) };
}

/** The orbit that frames the set voxels' box (or the grid) from azimuth, elevation
 * (degrees) in a picture of aspect = width / height. */
export function orbit(size, boxLo, boxHi, framing, azimuth, elevation, fov, aspect = 4 / 3) {
  const halfFov = radians(fov) / 2;
  const empty = boxLo.some((lo, a) => boxHi[a] <= lo);
  if (framing === "grid" || empty) {
    const radius = (Math.sqrt(3) / 2) * size;
    const half = size / 2;
    return { centre: [half, half, half], distance: (radius / Math.sin(halfFov)) * MARGIN,
      azimuth, elevation, fov };
  }
  const centre = boxLo.map((lo, a) => (lo + boxHi[a]) / 2);
  const { back, right, up } = directions(azimuth, elevation);
  const tanV = Math.tan(halfFov);
  const tanH = tanV * aspect;
  let fit = 0;
  for (const x of [boxLo[0], boxHi[0]]) {
    for (const y of [boxLo[1], boxHi[1]]) {
      for (const z of [boxLo[2], boxHi[2]]) {
        const c = [x - centre[0], y - centre[1], z - centre[2]];
        const lateral = Math.max(Math.abs(dot(c, right)) / tanH, Math.abs(dot(c, up)) / tanV);
        fit = Math.max(fit, dot(c, back) + lateral);
      }
    }
  }
  return { centre, distance: fit * BOX_MARGIN, azimuth, elevation, fov };
}

/** The rays of a width x height picture from an orbit: eye, forward (unit), right and up
 * (the image plane's half-width and half-height at distance 1), light (unit). */
export function basis(where, width, height, size) {
  const { back, right, up } = directions(where.azimuth, where.elevation);
  const eye = add(where.centre, back, where.distance);
  const forward = scale(back, -1);
  const tan = Math.tan(radians(where.fov) / 2);
  const [wr, wu, wf] = LIGHT_WEIGHTS;
  const light = unit(add(add(scale(right, wr), up, wu), forward, wf));
  return {
    eye,
    forward,
    right: scale(right, (tan * width) / height),
    up: scale(up, tan),
    light,
    aoRadius: Math.max(8, size / 32),
  };
}

/** The orbit moved by `delta` (grid coordinates): centre and eye together (fly, pan). */
export function moved(where, delta) {
  return { ...where, centre: add(where.centre, delta) };
}

/** Unit vectors of the orbit's camera: forward, right, up (for fly keys and panning). */
export function axes(where) {
  const b = basis(where, 1, 1, 1);
  return { forward: b.forward, right: unit(b.right), up: unit(b.up) };
}
