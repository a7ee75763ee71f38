import { api, EP, setCsrf, say } from "./api.js";

const form = document.getElementById("login-form");
const msg = document.getElementById("login-msg");
if (new URLSearchParams(location.search).get("changed")) {
  say(msg, "Your password was changed and every login of yours ended: log in with the new one.", "ok");
}

// Where to go after the login: ?next= only if it resolves to a page of this origin (a
// "/\\evil.example" passes a starts-with-one-slash test, and the URL parser takes the
// backslash for a slash: another origin).
function nextPage(role) {
  const p = new URLSearchParams(location.search).get("next");
  if (p) {
    try {
      const u = new URL(p, location.origin);
      if (u.origin === location.origin && p.startsWith("/")) return u.pathname + u.search + u.hash;
    } catch { /* not a URL: the default */ }
  }
  return role === "service" ? "/jog" : "/";
}

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  say(msg, "Logging in…");
  const body = { username: form.username.value.trim(), password: form.password.value };
  try {
    const r = await api(EP.login, { method: "POST", body });
    if (r && r.csrf_token) setCsrf(r.csrf_token);
    const role = (r && (r.role || (r.user && r.user.role))) || "";
    location.replace(nextPage(role));
  } catch (e) {
    say(msg, e.status === 401 ? "Wrong user name or password." : "Could not log in: " + e.message, "err");
    form.password.value = "";
    form.password.focus();
  }
});
