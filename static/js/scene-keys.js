// The console's STOP keys inside the 3D scene's frame (served into viser's page by the
// console's proxy, app/routes/viser_proxy.py).  Keys pressed while the scene has the focus
// (after turning the gizmo) never reach the console page: Escape, or Space outside a text
// field, asks the page that frames the scene to STOP; it checks that the message comes
// from its scene frame and sends the STOP with its own login (static/js/console.js).
"use strict";
(() => {
  if (window.parent === window) return; // the scene on its own: no console to ask
  // a text field's Space is its own; on a select or a slider Space is STOP, as on the
  // console's pages (static/js/api.js isTyping)
  const NOT_TEXT = new Set(["radio", "checkbox", "range", "button", "submit", "reset", "color", "file", "image"]);
  const typing = (t) => t && ((t.tagName === "INPUT" && !NOT_TEXT.has(t.type))
    || t.tagName === "TEXTAREA" || t.isContentEditable);
  window.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape" || (ev.key === " " && !typing(ev.target))) {
      ev.preventDefault();
      ev.stopPropagation();
      // no secret in it, and STOP is every role's: any console framing this scene may hear it
      window.parent.postMessage({ type: "mns-stop" }, "*");
    }
  }, true);
})();
