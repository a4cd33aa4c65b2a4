// The viewer: registers two clouds through this server's API (POST /v1/register/files, with
// display_points so the response carries the clouds and every step's anchors) and draws them.
// The state a test reads is on document.body.dataset (state, steps, shownStep) and on the
// elements' data- attributes (#transform's data-transform is the response's matrix as JSON).
import * as THREE from 'three';
import { OrbitControls } from '/viewer/static/vendor/three/OrbitControls.js';

const COLOURS = { source: 0xf28e2b, target: 0x4e79a7, sourceAnchor: 0xffd400, targetAnchor: 0x2ecc71 };
const $ = (id) => document.getElementById(id);
const state = { key: sessionStorage.getItem('amr-api-key') || '', result: null, positions: [] };

// ---------------------------------------------------------------- the API
function headers() {
  return state.key ? { 'X-API-Key': state.key } : {};
}

async function api(path, init = {}) {
  const response = await fetch(path, { ...init, headers: { ...headers(), ...(init.headers || {}) } });
  if (response.status === 401) {
    $('key-form').hidden = false;
    throw new Error('this server needs an API key: enter it above');
  }
  const body = await response.json().catch(() => null);
  if (!response.ok) {
    const error = body && body.error ? `${body.error.code}: ${body.error.message}` : `HTTP ${response.status}`;
    throw new Error(error);
  }
  return body;
}

function setStatus(text, kind) {
  $('status').textContent = text;
  if (kind) document.body.dataset.state = kind;
}

async function loadModels() {
  const listing = await api('/v2/models');
  const select = $('model');
  select.replaceChildren();
  for (const model of listing.models) {
    const option = new Option(`${model.name} ${model.versions.join(', ')}${model.ready ? '' : ` (${model.state})`}`,
                              model.name, false, model.name === listing.default_model);
    option.disabled = !model.ready;
    select.add(option);
  }
  $('server').textContent = `${listing.models.length} model(s), default ${listing.default_model}`;
}

async function loadExamples() {
  const listing = await api('/viewer/examples');
  for (const example of listing.examples) {
    const option = new Option(`${example.name}: ${example.summary}`, example.name);
    option.dataset.source = example.files.source;
    option.dataset.target = example.files.target;
    $('example').add(option);
  }
}

async function chosenFiles() {
  const option = $('example').selectedOptions[0];
  if (option && option.value) {
    const [source, target] = await Promise.all([option.dataset.source, option.dataset.target].map(async (url) => {
      const response = await fetch(url);
      if (!response.ok) throw new Error(`could not fetch the example (${url}: HTTP ${response.status})`);
      return response.blob();
    }));
    return [new File([source], 'source.npy'), new File([target], 'target.npy')];
  }
  const source = $('source-file').files[0];
  const target = $('target-file').files[0];
  if (!source || !target) throw new Error('choose a source and a target file, or an example');
  return [source, target];
}

function formFields() {
  const fields = { model: $('model').value, steps: $('steps').value, voxel_size: $('voxel-size').value,
                   hypotheses: $('hypotheses').value, refine: $('refine').value, intrinsics: $('intrinsics').value,
                   display_points: $('display-points').value };
  return Object.fromEntries(Object.entries(fields).filter(([, value]) => value !== ''));
}

async function register() {
  $('register').disabled = true;
  setStatus('registering...', 'registering');
  try {
    const [source, target] = await chosenFiles();
    const form = new FormData();
    form.append('source', source, source.name);
    form.append('target', target, target.name);
    for (const [name, value] of Object.entries(formFields())) form.append(name, value);
    const started = performance.now();
    const result = await api('/v1/register/files', { method: 'POST', body: form });
    show(result);
    setStatus(`registered ${source.name} onto ${target.name} in ${((performance.now() - started) / 1000).toFixed(2)} s ` +
              `(request ${result.request_id})`, 'registered');
  } catch (error) {
    setStatus(String(error.message || error), 'error');
  } finally {
    $('register').disabled = false;
  }
}

// ---------------------------------------------------------------- the scene
const canvas = $('view');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
renderer.setClearColor(0x111111);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(50, 1, 0.001, 1000);
const controls = new OrbitControls(camera, canvas);
const layers = { source: new THREE.Group(), target: new THREE.Group() };
scene.add(layers.source, layers.target);
layers.source.matrixAutoUpdate = false;

function decode(cloud) {
  // base64 little-endian float32 (the API's encoding) into a Float32Array of N * 3
  const bytes = Uint8Array.from(atob(cloud.data), (c) => c.charCodeAt(0));
  return new Float32Array(bytes.buffer);
}

function pointsObject(cloud, colour, size) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(decode(cloud), 3));
  return new THREE.Points(geometry, new THREE.PointsMaterial({ color: colour, size, sizeAttenuation: true }));
}

function resize() {
  const { clientWidth: width, clientHeight: height } = canvas;
  if (canvas.width !== width || canvas.height !== height) {
    renderer.setSize(width, height, false);
    camera.aspect = width / Math.max(height, 1);
    camera.updateProjectionMatrix();
  }
}

function animate() {
  resize();
  controls.update();
  renderer.render(scene, camera);
  requestAnimationFrame(animate);
}

function rowMajor(matrix) {
  return new THREE.Matrix4().set(...matrix.flat());
}

function fitCamera(target) {
  const box = new THREE.Box3().setFromObject(target);
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  const radius = Math.max(sphere.radius, 1e-6);
  controls.target.copy(sphere.center);
  camera.near = radius / 100;
  camera.far = radius * 100;
  camera.position.copy(sphere.center).add(new THREE.Vector3(0.6, -1.4, 1.0).normalize().multiplyScalar(radius * 2.6));
  camera.up.set(0, 0, 1);
  camera.updateProjectionMatrix();
  return radius;
}

// ---------------------------------------------------------------- a result
function show(result) {
  state.result = result;
  const display = result.display;
  for (const group of Object.values(layers)) {
    for (const child of [...group.children]) { child.geometry.dispose(); child.material.dispose(); group.remove(child); }
  }
  const target = pointsObject(display.target, COLOURS.target, 1);
  layers.target.add(target);
  const radius = fitCamera(target);
  const size = radius / 150;
  target.material.size = size;
  layers.source.add(pointsObject(display.source, COLOURS.source, size));
  // What the slider steps through: the clouds as sent, X_0 .. X_k, and the final transform when
  // refinement moved it past the chain's last step.
  state.positions = [{ label: 'before: the source as sent', transform: null, step: null }];
  result.steps.forEach((step, index) => state.positions.push({
    label: step.step === 0 ? 'X_0, the prior' : `X_${step.step}, after step model f_${step.model}`,
    transform: step.transform, step: index }));
  const last = result.steps[result.steps.length - 1].transform;
  if (JSON.stringify(last) !== JSON.stringify(result.transform)) {
    state.positions.push({ label: 'final (refined)', transform: result.transform, step: null });
  }
  const slider = $('step');
  slider.max = String(state.positions.length - 1);
  slider.disabled = false;
  document.body.dataset.steps = String(result.steps.length);
  showPosition(state.positions.length - 1);
  showPanel(result);
  const note = [['source', display.source.shape[0], display.source_total],
                ['target', display.target.shape[0], display.target_total]]
    .map(([name, shown, total]) => (shown < total ? `${name}: ${shown} of ${total} points shown (subsampled for display)`
                                                   : `${name}: all ${total} points`));
  $('display-note').textContent = note.join('; ');
}

function showPosition(index) {
  const position = state.positions[index];
  $('step').value = String(index);
  const matrix = position.transform ? rowMajor(position.transform) : new THREE.Matrix4();
  layers.source.matrix.copy(matrix);
  layers.source.matrixWorldNeedsUpdate = true;
  // anchors: what step k read (its anchors were found under X_{k-1}); points of each cloud, so
  // the source's move with it
  for (const group of Object.values(layers)) {
    for (const child of group.children.slice(1)) { child.geometry.dispose(); child.material.dispose(); group.remove(child); }
  }
  let anchorText = '';
  const drawn = state.result.display.steps[position.step ?? -1];
  if (drawn && drawn.source_anchors) {
    const size = layers.target.children[0].material.size * 2.5;
    layers.source.add(pointsObject(drawn.source_anchors, COLOURS.sourceAnchor, size));
    layers.target.add(pointsObject(drawn.target_anchors, COLOURS.targetAnchor, size));
    anchorText = ` · anchors: ${drawn.source_anchors.shape[0]} source, ${drawn.target_anchors.shape[0]} target`;
    $('step-label').dataset.anchors = `${drawn.source_anchors.shape[0]},${drawn.target_anchors.shape[0]}`;
  } else {
    delete $('step-label').dataset.anchors;
  }
  $('step-label').textContent = position.label + anchorText;
  document.body.dataset.shownStep = String(index);
}

function fixed(value, digits = 4) {
  if (value === null || value === undefined) return '–';
  if (typeof value !== 'number') return String(value);
  return Number.isInteger(value) ? String(value) : value.toFixed(digits);
}

function table(id, rows) {
  $(id).replaceChildren(...rows.map(([name, value]) => {
    const row = document.createElement('tr');
    row.append(Object.assign(document.createElement('td'), { textContent: name }),
               Object.assign(document.createElement('td'), { textContent: value }));
    row.dataset.name = name;
    return row;
  }));
}

function showPanel(result) {
  const registered = $('registered');
  registered.textContent = result.registered === null ? 'not calibrated' : (result.registered ? 'yes' : 'no');
  registered.className = result.registered === null ? '' : (result.registered ? 'yes' : 'no');
  $('confidence').textContent = fixed(result.confidence, 3);
  const transform = $('transform');
  transform.textContent = result.transform.map((row) => row.map((v) => v.toFixed(6).padStart(11)).join(' ')).join('\n');
  transform.dataset.transform = JSON.stringify(result.transform);
  $('copy').disabled = false;
  table('quality', Object.entries(result.quality).map(([name, value]) => [name, fixed(value)]));
  table('timings', Object.entries(result.timings).map(([name, value]) => [name, fixed(value, 3)]));
  const run = [['model', `${result.model.name} ${result.model.version}`], ['steps run', String(result.steps.length - 1)],
               ['stopped early', String(result.stopped_early)]];
  if (result.scale) run.push(['voxel size', fixed(result.scale.voxel_size, 5)], ['scale', result.scale.strategy]);
  if (result.hypotheses) run.push(['hypotheses tried', String(result.hypotheses.tried)],
                                  ['hypotheses refined', String(result.hypotheses.refined)]);
  table('run', run);
}

async function copyTransform() {
  const text = JSON.stringify(state.result.transform);
  try {
    await navigator.clipboard.writeText(text);
  } catch {
    // no clipboard permission (plain http, some browsers): the old way
    const area = Object.assign(document.createElement('textarea'), { value: text });
    document.body.append(area);
    area.select();
    document.execCommand('copy');
    area.remove();
  }
  $('copy').textContent = 'Copied';
  setTimeout(() => { $('copy').textContent = 'Copy transform'; }, 1500);
}

// ---------------------------------------------------------------- start
$('register').addEventListener('click', register);
$('step').addEventListener('input', (event) => showPosition(Number(event.target.value)));
$('copy').addEventListener('click', copyTransform);
$('key-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  state.key = $('api-key').value;
  sessionStorage.setItem('amr-api-key', state.key);
  try {
    await loadModels();
    $('key-form').hidden = true;
    setStatus('key accepted', 'ready');
  } catch (error) {
    setStatus(String(error.message || error), 'error');
  }
});
requestAnimationFrame(animate);
Promise.all([loadExamples(), loadModels()])
  .then(() => setStatus('choose two clouds or an example, then Register', 'ready'))
  .catch((error) => setStatus(String(error.message || error), $('key-form').hidden ? 'error' : 'needs-key'));
