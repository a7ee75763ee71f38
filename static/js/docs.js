// The API reference page (/docs): /openapi.json, which needs a login, rendered here with
// no script from elsewhere (the console fetches nothing from the network at run time).
import { requireLogin } from "./api.js";

const el = (tag, attrs = {}, ...kids) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else e.setAttribute(k, v);
  }
  for (const k of kids) e.append(k instanceof Node ? k : document.createTextNode(String(k)));
  return e;
};

function resolve(doc, schema) {
  let s = schema || {};
  for (let i = 0; s.$ref && i < 8; i++) {
    s = s.$ref.replace(/^#\//, "").split("/").reduce((o, k) => (o || {})[k], doc) || {};
  }
  return s;
}

function typeOf(doc, schema) {
  const s = resolve(doc, schema);
  if (schema && schema.$ref) return schema.$ref.split("/").pop();
  if (s.anyOf || s.oneOf) return (s.anyOf || s.oneOf).map((x) => typeOf(doc, x)).join(" | ");
  if (s.enum) return s.enum.map((x) => JSON.stringify(x)).join(" | ");
  if (s.type === "array") {
    const item = s.prefixItems ? `[${s.prefixItems.map((x) => typeOf(doc, x)).join(", ")}]`
      : `${typeOf(doc, s.items)}[]`;
    const n = s.minItems !== undefined && s.minItems === s.maxItems ? ` (${s.minItems})` : "";
    return item + n;
  }
  const bounds = [];
  for (const [k, sym] of [["minimum", ">="], ["exclusiveMinimum", ">"], ["maximum", "<="], ["exclusiveMaximum", "<"]]) {
    if (s[k] !== undefined) bounds.push(`${sym} ${s[k]}`);
  }
  return (s.type || "any") + (bounds.length ? ` (${bounds.join(", ")})` : "");
}

function fields(doc, schema, seen = new Set()) {
  const s = resolve(doc, schema);
  const name = schema && schema.$ref;
  if (!s.properties || (name && seen.has(name))) return null;
  if (name) seen.add(name); // a model inside itself is not expanded again
  const req = new Set(s.required || []);
  const body = el("tbody");
  for (const [k, p] of Object.entries(s.properties)) {
    const r = resolve(doc, p);
    const sub = fields(doc, p.items || p, seen);
    const desc = el("td", {}, p.description || r.description || "");
    if (sub) desc.append(el("details", {}, el("summary", {}, typeOf(doc, p)), sub));
    body.append(el("tr", {}, el("td", {}, el("code", {}, k)), el("td", {}, typeOf(doc, p)),
      el("td", {}, req.has(k) ? "required" : ""), desc));
  }
  if (name) seen.delete(name); // a model used twice in one body is shown twice
  return el("table", { class: "fields" },
    el("thead", {}, el("tr", {}, el("th", {}, "field"), el("th", {}, "type"), el("th", {}, ""), el("th", {}, "meaning"))), body);
}

function operation(doc, path, method, op) {
  const box = el("details", { class: "op", "data-search": `${method} ${path} ${op.summary || ""} ${op.description || ""}`.toLowerCase() });
  box.append(el("summary", {}, el("span", { class: `verb ${method}` }, method.toUpperCase()), " ",
    el("code", {}, path), " ", el("span", { class: "muted" }, op.summary || "")));
  if (op.description) box.append(el("p", { class: "desc" }, op.description));
  const params = op.parameters || [];
  if (params.length) {
    const body = el("tbody");
    for (const p of params) {
      body.append(el("tr", {}, el("td", {}, el("code", {}, p.name)), el("td", {}, p.in),
        el("td", {}, typeOf(doc, p.schema)), el("td", {}, p.required ? "required" : ""),
        el("td", {}, p.description || (p.schema || {}).description || "")));
    }
    box.append(el("h3", {}, "Parameters"), el("table", { class: "fields" }, body));
  }
  const rb = op.requestBody && op.requestBody.content && op.requestBody.content["application/json"];
  if (rb) {
    box.append(el("h3", {}, `Body (JSON): ${typeOf(doc, rb.schema)}`));
    const t = fields(doc, rb.schema);
    if (t) box.append(t);
  }
  const codes = el("ul", { class: "codes" });
  for (const [code, r] of Object.entries(op.responses || {})) {
    const c = r.content && r.content["application/json"];
    codes.append(el("li", {}, el("code", {}, code), " ", r.description || "",
      c && c.schema ? ` (${typeOf(doc, c.schema)})` : ""));
  }
  box.append(el("h3", {}, "Answers"), codes);
  return box;
}

async function main() {
  const me = await requireLogin();
  document.getElementById("user-name").textContent = `${me.name} (${me.role})`;
  const r = await fetch("/openapi.json", { credentials: "same-origin" });
  const msg = document.getElementById("docs-msg");
  if (!r.ok) { msg.textContent = `The API document could not be read (HTTP ${r.status}).`; return; }
  const doc = await r.json();
  document.getElementById("api-version").textContent = `${doc.info.title} ${doc.info.version}`;
  const ops = document.getElementById("ops");
  for (const [path, item] of Object.entries(doc.paths || {})) {
    for (const method of ["get", "post", "put", "patch", "delete"]) {
      if (item[method]) ops.append(operation(doc, path, method, item[method]));
    }
  }
  msg.textContent = `${ops.children.length} operations.`;
  document.getElementById("filter").addEventListener("input", (e) => {
    const q = e.target.value.trim().toLowerCase();
    let shown = 0;
    for (const op of ops.children) {
      const hit = !q || op.dataset.search.includes(q);
      op.classList.toggle("hidden", !hit);
      shown += hit ? 1 : 0;
    }
    msg.textContent = `${shown} of ${ops.children.length} operations.`;
  });
}

main();
