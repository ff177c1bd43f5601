// The dalf-retrieval page: search by photo (with an optional mask), the hits as a grid or
// grouped by object, the verified correspondences of a hit, the collection's groups of
// linked views, the index's summary and images, and writes.
// Plain JavaScript served by the package: no build step, nothing from elsewhere.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  file: null,        // the query photo (File or Blob)
  bitmap: null,      // the photo decoded, EXIF orientation applied as the server applies it
  maskFile: null,    // an uploaded mask
  maskDrawn: false,
  lastQuery: null,   // {query_id, bitmap, name}
  match: null,       // the match view's {image, match}
  info: null,
  galleryNext: 0,
  galleryLoading: false,
};

// ---------------------------------------------------------------------------- helpers
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = value;
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value);
  }
  for (const child of children) node.append(child);
  return node;
}

function say(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.className = "message" + (kind === "info" ? " info" : "");
  box.hidden = !text;
}

async function api(path, options = {}) {
  const response = await fetch(path, options);
  let body = null;
  try { body = await response.json(); } catch (_) { /* not JSON */ }
  if (!response.ok) {
    const error = new Error((body && body.error) || `${response.status} ${response.statusText}`);
    error.status = response.status;
    throw error;
  }
  return body;
}

function writeHeaders() {
  const token = $("token").value.trim();
  if (token) sessionStorage.setItem("dalf-token", token);
  return token ? { Authorization: `Bearer ${token}` } : {};
}

function thumbnailUrl(id, size = 256) { return `/api/images/${id}/thumbnail?size=${size}`; }

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const image = new Image();
    image.onload = () => resolve(image);
    image.onerror = () => reject(new Error("the image could not be loaded"));
    image.src = url;
  });
}

// ---------------------------------------------------------------------------- tabs
function showTab(name) {
  for (const button of document.querySelectorAll("nav button")) button.classList.toggle("active", button.dataset.tab === name);
  for (const section of document.querySelectorAll(".tab")) section.hidden = section.id !== `tab-${name}`;
  if (name === "index") refreshIndexTab();
  if (name === "groups") loadGroups();
  if (name === "api") showEndpoints();
}

// ---------------------------------------------------------------------------- the query photo and its mask
async function usePhoto(file) {
  if (!file) return;
  if (file.type && !file.type.startsWith("image/")) { say(`${file.name}: not an image`); return; }
  let bitmap;
  try { bitmap = await createImageBitmap(file); } catch (_) { say(`${file.name || "the photo"}: this browser cannot decode it`); return; }
  say("");
  Object.assign(state, { file, bitmap, maskFile: null, maskDrawn: false });
  const photo = $("photo"), mask = $("mask-canvas");
  photo.width = mask.width = bitmap.width;
  photo.height = mask.height = bitmap.height;
  photo.getContext("2d").drawImage(bitmap, 0, 0);
  mask.getContext("2d").clearRect(0, 0, mask.width, mask.height);
  $("mask-input").value = "";
  $("drop").hidden = true;
  $("preview").hidden = $("mask-tools").hidden = $("new-photo").hidden = false;
  $("search-button").disabled = false;
  updateMaskState();
  search();
}

function updateMaskState() {
  $("mask-state").textContent = state.maskFile ? `mask: ${state.maskFile.name}` : state.maskDrawn ? "mask: drawn" : "no mask (whole photo)";
}

function setupMaskDrawing() {
  const canvas = $("mask-canvas");
  let drawing = false, last = null;
  const point = (event) => {
    const box = canvas.getBoundingClientRect();
    return [(event.clientX - box.left) * canvas.width / box.width, (event.clientY - box.top) * canvas.height / box.height];
  };
  const stroke = (from, to) => {
    const context = canvas.getContext("2d");
    context.globalCompositeOperation = $("erase-mask").checked ? "destination-out" : "source-over";
    context.strokeStyle = context.fillStyle = "#ff1744";
    context.lineCap = "round";
    const scale = canvas.width / canvas.getBoundingClientRect().width;
    context.lineWidth = Number($("brush").value) * scale;
    context.beginPath();
    context.moveTo(...from);
    context.lineTo(...to);
    context.stroke();
  };
  canvas.addEventListener("pointerdown", (event) => {
    if (!$("draw-mask").checked) return;
    drawing = true;
    last = point(event);
    canvas.setPointerCapture(event.pointerId);
    stroke(last, last);
  });
  canvas.addEventListener("pointermove", (event) => {
    if (!drawing) return;
    const next = point(event);
    stroke(last, next);
    last = next;
  });
  const finish = () => {
    if (!drawing) return;
    drawing = false;
    state.maskDrawn = true;
    state.maskFile = null;
    updateMaskState();
  };
  canvas.addEventListener("pointerup", finish);
  canvas.addEventListener("pointercancel", finish);
  $("draw-mask").addEventListener("change", () => canvas.classList.toggle("drawing", $("draw-mask").checked));
  $("clear-mask").addEventListener("click", () => {
    canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
    Object.assign(state, { maskDrawn: false, maskFile: null });
    $("mask-input").value = "";
    updateMaskState();
  });
  $("mask-input").addEventListener("change", () => {
    state.maskFile = $("mask-input").files[0] || null;
    state.maskDrawn = false;
    canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
    updateMaskState();
  });
}

// The drawn mask as a black-and-white PNG of the photo's size (white = object).
function drawnMask() {
  const source = $("mask-canvas");
  const pixels = source.getContext("2d").getImageData(0, 0, source.width, source.height);
  const data = pixels.data;
  let any = false;
  for (let i = 0; i < data.length; i += 4) {
    const on = data[i + 3] > 0 ? 255 : 0;
    any = any || on > 0;
    data[i] = data[i + 1] = data[i + 2] = on;
    data[i + 3] = 255;
  }
  if (!any) return Promise.resolve(null);
  const canvas = el("canvas");
  canvas.width = source.width;
  canvas.height = source.height;
  canvas.getContext("2d").putImageData(pixels, 0, 0);
  return new Promise((resolve) => canvas.toBlob(resolve, "image/png"));
}

function setupDrop() {
  const drop = $("drop");
  drop.addEventListener("dragover", (event) => { event.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (event) => {
    event.preventDefault();
    drop.classList.remove("over");
    usePhoto(event.dataTransfer.files[0]);
  });
  drop.addEventListener("keydown", (event) => { if (event.key === "Enter") $("image-input").click(); });
  $("image-input").addEventListener("change", () => usePhoto($("image-input").files[0]));
  document.addEventListener("paste", (event) => {
    const item = [...(event.clipboardData || {}).items || []].find((i) => i.type.startsWith("image/"));
    if (item) usePhoto(item.getAsFile());
  });
  $("new-photo").addEventListener("click", () => {
    $("image-input").value = "";
    $("preview").hidden = $("mask-tools").hidden = $("new-photo").hidden = true;
    $("drop").hidden = false;
    $("search-button").disabled = true;
  });
}

// ---------------------------------------------------------------------------- searching
async function search(event) {
  if (event) event.preventDefault();
  if (!state.file) return;
  const form = new FormData();
  form.append("image", state.file, state.file.name || "photo.png");
  const mask = state.maskFile || (state.maskDrawn ? await drawnMask() : null);
  if (mask) form.append("mask", mask, state.maskFile ? state.maskFile.name : "mask.png");
  const byObject = $("answer-kind").value === "objects";
  const params = new URLSearchParams(byObject ? { k: $("k").value || 20 }
    : { k: $("k").value || 20, rerank: $("rerank").value || 0, expand: $("expand").checked });
  $("search-button").disabled = true;
  $("query-summary").textContent = "searching…";
  try {
    const result = await api(`/api/${byObject ? "identify" : "query"}?${params}`, { method: "POST", body: form });
    state.lastQuery = { query_id: result.query_id, bitmap: state.bitmap, name: state.file.name || "query" };
    say("");
    const found = byObject ? `${result.objects.length} object${result.objects.length === 1 ? "" : "s"}` : `${result.hits.length} hits`;
    $("query-summary").textContent = `${found} · ${result.keypoints} keypoints in the query · ${result.seconds.total.toFixed(2)} s`;
    if (byObject) showObjects(result.objects); else showHits(result.hits);
    $("search-button").disabled = false;
  } catch (error) {
    $("query-summary").textContent = "";
    // the photo itself was refused (unreadable, too large, no keypoints): searching it again cannot help
    const photoRefused = [400, 413, 415, 422].includes(error.status);
    say(photoRefused ? `${error.message} Choose another photo.` : error.message);
    $("search-button").disabled = photoRefused;
  }
}

function card(item, caption, onOpen) {
  const figure = el("figure", { class: "card", tabindex: "0", "data-id": item.id, "data-path": item.path },
    el("div", { class: "thumb" }, el("img", { src: thumbnailUrl(item.id), alt: item.path, loading: "lazy", decoding: "async" })),
    caption);
  figure.addEventListener("click", (event) => { if (!event.target.closest("button")) onOpen(item); });
  figure.addEventListener("keydown", (event) => { if (event.key === "Enter") onOpen(item); });
  return figure;
}

// The results area emptied for an answer of ``items`` ("hits" or "objects", laid out as ``layout``),
// saying so when there are none and when none is confident; null when there is nothing to show.
function answerArea(items, kind, layout) {
  const area = $("results");
  area.className = layout;
  area.replaceChildren();
  if (!items.length) { area.append(el("p", { class: "hint", text: `No ${kind}.` })); return null; }
  if (items.some((item) => item.confident !== null) && !items.some((item) => item.confident)) {
    area.append(el("p", { class: "notice", text: "No confident match: nothing indexed shares more verified matches with this photo " +
      `than unrelated images do. The object is probably not in the collection; the closest ${kind === "hits" ? "images" : kind} follow.` }));
  }
  return area;
}

function showHits(hits) {
  answerArea(hits, "hits", "grid")?.append(...hits.map(hitCard));
}

// One hit as a card: its rank, score, label, verified count and whether it is confident; a click opens its matches.
function hitCard(hit) {
  const confident = hit.confident && hit.verified > 0;  // green only for evidence there is
  const verified = hit.verified === null ? el("span", { class: "verified none", text: "not re-ranked" })
    : el("span", { class: confident ? "verified confident" : "verified weak",
                   title: `significance ${hit.significance.toFixed(1)}: the chance that unrelated images match this well is 1 in 10^${hit.significance.toFixed(0)}`,
                   text: confident ? `✓ ${hit.verified} verified` : hit.verified === 0 ? "no verified match" : `${hit.verified} verified, not confident` });
  const caption = el("figcaption", {},
    el("div", { class: "head" }, el("span", { class: "rank", text: `#${hit.rank}` }), el("span", { class: "score", text: hit.score.toFixed(3) })),
    el("div", { class: "head" }, el("span", { class: "label", text: hit.label || "(top folder)" }), verified),
    el("div", { class: "path", title: hit.absolute_path, text: hit.path }));
  const shown = card(hit, caption, openMatch);
  if (hit.confident !== null && !confident) shown.classList.add("unconfident");
  return shown;
}

// The "objects" answer: one row per object (label), its score and confident mark, then its views as cards.
function showObjects(objects) {
  const list = answerArea(objects, "objects", "objects");
  if (!list) return;
  objects.forEach((object, i) => {
    const mark = object.confident === null ? el("span", { class: "verified none", text: "not re-ranked" })
      : el("span", { class: object.confident ? "verified confident" : "verified weak", text: object.confident ? "✓ confident" : "not confident" });
    const views = `${object.views.length} view${object.views.length === 1 ? "" : "s"} among the hits`;
    const row = el("section", { class: object.confident === false ? "object unconfident" : "object", "data-label": object.label },
      el("header", { class: "head" }, el("span", { class: "rank", text: `#${i + 1}` }), el("span", { class: "label", text: object.label }),
        el("span", { class: "score", title: "the significances of its best 3 views added up", text: `score ${object.score.toFixed(1)}` }), mark,
        el("span", { class: "hint", text: views })),
      el("div", { class: "grid" }, ...object.views.map(hitCard)));
    list.append(row);
  });
}

// ---------------------------------------------------------------------------- the match view
const MATCH_LINES = 120;  // lines drawn by default: hundreds hide the pictures

async function openMatch(hit) {
  const dialog = $("match-view");
  $("match-title").textContent = `${state.lastQuery.name} ↔ ${hit.path}`;
  $("match-info").textContent = "matching…";
  const canvas = $("match-canvas");
  canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
  if (!dialog.open) dialog.showModal();
  try {
    const params = new URLSearchParams({ query_id: state.lastQuery.query_id, image_id: hit.id });
    const [match, image] = await Promise.all([api(`/api/match?${params}`), loadImage(thumbnailUrl(hit.id, 1024))]);
    state.match = { image, match };
    redrawMatch();
    $("match-info").textContent = `${match.verified} verified match${match.verified === 1 ? "" : "es"} · ${match.query_keypoints} keypoints in the query, ` +
      `${match.image_keypoints} in ${match.path} (${match.image_size[0]} × ${match.image_size[1]})`;
  } catch (error) {
    $("match-info").textContent = error.status === 404 ? `${error.message}` : `could not match: ${error.message}`;
  }
}

function redrawMatch() {
  if (!state.match) return;
  const { image, match } = state.match;
  const every = $("match-all").checked || match.matches.length <= MATCH_LINES;
  const step = every ? 1 : match.matches.length / MATCH_LINES;
  const shown = every ? match.matches : Array.from({ length: MATCH_LINES }, (_, i) => match.matches[Math.floor(i * step)]);
  drawMatches($("match-canvas"), state.lastQuery.bitmap, image, match, shown);
}

function drawMatches(canvas, left, right, match, lines) {
  const height = Math.min(520, Math.max(360, left.height, right.height));
  const sl = height / left.height, sr = height / right.height;
  const widthLeft = Math.round(left.width * sl), widthRight = Math.round(right.width * sr), gap = 12;
  canvas.width = widthLeft + gap + widthRight;
  canvas.height = height;
  const context = canvas.getContext("2d");
  context.fillStyle = "#fff";
  context.fillRect(0, 0, canvas.width, canvas.height);
  context.drawImage(left, 0, 0, widthLeft, height);
  context.drawImage(right, widthLeft + gap, 0, widthRight, height);
  // keypoints are in each image's own pixels: the query's, and the indexed file's (the thumbnail is smaller)
  const qx = widthLeft / match.query_size[0], qy = height / match.query_size[1];
  const ix = widthRight / match.image_size[0], iy = height / match.image_size[1];
  context.lineWidth = 1.2;
  lines.forEach(([x1, y1, x2, y2], i) => {
    context.strokeStyle = context.fillStyle = `hsl(${(i * 47) % 360} 85% 50% / 0.85)`;
    const a = [x1 * qx, y1 * qy], b = [widthLeft + gap + x2 * ix, y2 * iy];
    context.beginPath();
    context.moveTo(...a);
    context.lineTo(...b);
    context.stroke();
    for (const [x, y] of [a, b]) { context.beginPath(); context.arc(x, y, 2.5, 0, 2 * Math.PI); context.fill(); }
  });
}

// ---------------------------------------------------------------------------- the groups tab
const GROUP_SHOWN = 12;  // thumbnails shown per group before "show all"

async function loadGroups(event) {
  if (event) event.preventDefault();
  const minimum = $("groups-min").value || 2;
  $("groups-summary").textContent = "grouping…";
  try {
    const found = await api(`/api/groups?${new URLSearchParams({ min_size: minimum })}`);
    $("groups-summary").textContent = `${found.groups.length} group${found.groups.length === 1 ? "" : "s"} of ${minimum} views or more · ` +
      `${found.alone.toLocaleString()} of ${found.images.toLocaleString()} images linked to no other`;
    $("groups").replaceChildren(...found.groups.map(groupRow));
    if (!found.groups.length) $("groups").append(el("p", { class: "hint", text: "No views are linked to each other yet." }));
  } catch (error) {
    $("groups-summary").textContent = "";
    say(error.message);
  }
}

function groupRow(group, i) {
  const labels = Object.entries(group.labels).map(([label, count]) => `${label} (${count})`).join(", ");
  const header = el("header", { class: "head" }, el("span", { class: "rank", text: `Group ${i + 1}` }),
    el("span", { class: "hint", text: `${group.ids.length} views` }), el("span", { class: "label", text: labels }));
  if (Object.keys(group.labels).length > 1) header.append(el("span", { class: "mixed", text: "several labels" }));
  const grid = el("div", { class: "grid" });
  const show = (count) => grid.replaceChildren(...group.ids.slice(0, count).map((id, j) => {
    const item = { id, path: group.paths[j] };
    return card(item, el("figcaption", {}, el("div", { class: "path", title: item.path, text: item.path })),
      () => window.open(thumbnailUrl(id, 1024), "_blank", "noopener"));
  }));
  show(GROUP_SHOWN);
  const row = el("section", { class: "object group" }, header, grid);
  if (group.ids.length > GROUP_SHOWN) {
    const all = el("button", { type: "button", text: `Show all ${group.ids.length}` });
    all.addEventListener("click", () => { show(group.ids.length); all.remove(); });
    row.append(all);
  }
  return row;
}

// ---------------------------------------------------------------------------- the index tab
async function loadInfo() {
  try {
    state.info = await api("/api/info");
  } catch (error) {
    say(error.message);
    return null;
  }
  const info = state.info;
  $("index-badge").textContent = info.state === "ready"
    ? `${info.images.toLocaleString()} images · ${info.method} · ${info.directory}` : `no index (${info.state})`;
  const writes = info.server.writes;
  $("write-panel").hidden = writes === "off";
  $("token-row").hidden = writes !== "token";
  $("write-mode").textContent = writes === "token" ? "Writes need the server's token." : "Writes are open (this server listens on this machine only).";
  if (info.state !== "ready") say(`No index in ${info.directory} yet (${info.state}).`, "info");
  return info;
}

const KEY_FACTS = ["directory", "images", "labels", "keypoints", "images_without_keypoints", "skipped", "vocabulary", "method",
  "precision", "encoding", "search", "disk_bytes", "roots"];

function rowsOf(pairs) {
  return pairs.map(([key, value]) => el("tr", {},
    el("td", { text: key.replaceAll("_", " ") }),
    el("td", { text: Array.isArray(value) ? value.join(", ") : value === null || value === undefined ? "—" : String(value) })));
}

async function refreshIndexTab() {
  if (await showFacts()) loadGallery(true);
}

async function showFacts() {
  const info = await loadInfo();
  if (!info) return null;
  const facts = KEY_FACTS.filter((key) => key in info).map((key) => [key, key === "disk_bytes" ? `${(info[key] / 1048576).toFixed(1)} MiB` : info[key]]);
  facts.push(["server writes", info.server.writes], ["upload limit", `${(info.server.max_upload_bytes / 1048576).toFixed(0)} MiB, ${info.server.max_pixels.toLocaleString()} pixels`]);
  $("summary").replaceChildren(...rowsOf(facts));
  const rest = Object.entries(info).filter(([key]) => key !== "server" && !KEY_FACTS.includes(key));
  rest.push(...Object.entries(info.server).map(([key, value]) => [`server ${key}`, value]));
  $("settings").replaceChildren(...rowsOf(rest));
  return info;
}

async function loadGallery(restart = false) {
  if (state.galleryLoading || (!restart && state.galleryNext === null)) return;
  state.galleryLoading = true;
  if (restart) { state.galleryNext = 0; $("gallery").replaceChildren(); }
  const params = new URLSearchParams({ after: state.galleryNext, limit: 60 });
  if ($("browse-search").value) params.set("search", $("browse-search").value);
  if ($("browse-label").value) params.set("label", $("browse-label").value);
  try {
    const page = await api(`/api/images?${params}`);
    state.galleryTotal = page.total;
    $("gallery-total").textContent = `(${page.total.toLocaleString()})`;
    const writable = state.info && state.info.server.writes !== "off";
    for (const image of page.images) {
      const caption = el("figcaption", {},
        el("div", { class: "head" }, el("span", { class: "label", text: image.label || "(top folder)" }), el("span", { class: "hint", text: `${image.keypoints} kp` })),
        el("div", { class: "path", title: image.absolute_path, text: image.path }));
      if (writable) caption.append(el("button", { type: "button", class: "remove", text: "Remove from index", onclick: () => removeImage(image) }));
      $("gallery").append(card(image, caption, () => window.open(thumbnailUrl(image.id, 1024), "_blank", "noopener")));
    }
    state.galleryNext = page.next;
    $("more").hidden = page.next === null;
  } catch (error) {
    say(error.message);
  } finally {
    state.galleryLoading = false;
  }
}

async function removeImage(image) {
  if (!confirm(`Remove ${image.path} from the index? The file stays where it is.`)) return;
  try {
    await api(`/api/images/${image.id}`, { method: "DELETE", headers: writeHeaders() });
    say(`removed ${image.path}`, "info");
    document.querySelector(`#gallery [data-id="${image.id}"]`)?.remove();
    state.galleryTotal = Math.max(0, (state.galleryTotal || 1) - 1);
    $("gallery-total").textContent = `(${state.galleryTotal.toLocaleString()})`;
    await showFacts();  // the header and the table: every count on the tab agrees
  } catch (error) { say(error.message); }
}

function reportAdded(result) {
  const skipped = Object.entries(result.skipped).map(([path, why]) => `${path} (${why})`);
  say(`${result.added.length} added, ${result.unchanged.length} unchanged` + (skipped.length ? `, skipped: ${skipped.join("; ")}` : ""),
    skipped.length ? "error" : "info");
  refreshIndexTab();
}

function setupWrites() {
  $("token").value = sessionStorage.getItem("dalf-token") || "";
  $("upload-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const form = new FormData();
    for (const file of $("upload-files").files) form.append("files", file, file.name);
    form.append("folder", $("upload-folder").value.trim());
    try {
      reportAdded(await api("/api/images", { method: "POST", body: form, headers: writeHeaders() }));
      $("upload-form").reset();  // a sent form is emptied, so nothing is sent twice by mistake
    } catch (error) { say(error.message); }
  });
  $("paths-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const paths = $("paths").value.split(",").map((p) => p.trim()).filter(Boolean);
    try {
      reportAdded(await api("/api/images/paths", {
        method: "POST", body: JSON.stringify({ paths }), headers: { "Content-Type": "application/json", ...writeHeaders() },
      }));
      $("paths").value = "";
    } catch (error) { say(error.message); }
  });
  $("browse-form").addEventListener("submit", (event) => { event.preventDefault(); loadGallery(true); });
  $("more").addEventListener("click", () => loadGallery());
  new IntersectionObserver((entries) => {
    if (entries.some((e) => e.isIntersecting) && !$("tab-index").hidden) loadGallery();
  }).observe($("more"));
}

async function showEndpoints() {
  try {
    const schema = await api("/openapi.json");
    const rows = [];
    for (const [path, operations] of Object.entries(schema.paths)) {
      for (const [method, operation] of Object.entries(operations)) {
        const params = (operation.parameters || []).map((p) => p.name).join(", ");
        rows.push(el("tr", {}, el("td", {}, el("code", { text: `${method.toUpperCase()} ${path}` })),
          el("td", { text: operation.summary || "" }), el("td", { class: "hint", text: params })));
      }
    }
    $("endpoints").replaceChildren(...rows);
  } catch (error) { say(error.message); }
}

// ---------------------------------------------------------------------------- start
document.addEventListener("DOMContentLoaded", () => {
  for (const button of document.querySelectorAll("nav button")) button.addEventListener("click", () => showTab(button.dataset.tab));
  setupDrop();
  setupMaskDrawing();
  setupWrites();
  $("options").addEventListener("submit", search);
  $("answer-kind").addEventListener("change", () => {  // objects are identified as the engine defaults say: no re-rank or expansion to choose
    for (const id of ["rerank", "expand"]) $(id).disabled = $("answer-kind").value === "objects";
    if (state.file) search();
  });
  $("groups-form").addEventListener("submit", loadGroups);
  $("match-close").addEventListener("click", () => $("match-view").close());
  $("match-all").addEventListener("change", redrawMatch);
  loadInfo();
});
