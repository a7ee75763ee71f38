import { api, EP, setCsrf, say } from "./api.js";

const form = document.getElementById("login-form");
const msg = document.getElementById("login-msg");

function nextPage(role) {
  const p = new URLSearchParams(location.search).get("next");
  if (p && p.startsWith("/") && !p.startsWith("//")) return p;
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
